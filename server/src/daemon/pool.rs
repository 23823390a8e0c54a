//! The solver pool as the loop runs it: which calibration runs where and when, and what its
//! waiters are told meanwhile.
//!
//! A calibration's cost grows with the robot's samples, from a fraction of a millisecond (20
//! samples) to seconds (hundreds of thousands). The pool has two classes of solver threads so
//! that neither kind of solve spoils the other, nor ingest:
//! - **small** solves (at most [`SMALL_JOB_SAMPLES`] samples, no cross-validation) run on one
//!   thread at raised priority with a short slice: a request from a robot's control software is
//!   answered in milliseconds even while the machine streams batches;
//! - **large** solves run on [`super::DaemonConfig::solver_threads`] threads at nice +10: they
//!   take what CPU ingest leaves, so ingest keeps its rate while they run (the scheduler gives a
//!   nice +10 thread about a tenth of a nice 0 one's share when both want a core).
//!
//! Each class has its own queue, served in arrival order, and a job is handed to a thread only
//! when one of its class is free, so the loop knows each waiting calibration's place: it tells
//! the waiters with `Queued { ahead }` when the calibration is queued, whenever its place
//! changes, and once a second while it waits (which also keeps the client from asking again).
//! One slot per robot: a request for a robot that is already waiting joins it (its options
//! win); one for a robot whose solve is running waits in the robot's `queued` slot and joins the
//! back of the queue when that solve ends, so one busy robot cannot keep the others waiting.
//!
//! May call: the store (reading a robot's samples and nominal) and the reply path. Runs on the
//! loop.

use super::*;

/// The most samples of a solve on the small-solve thread: a 6-joint solve over this many takes
/// about 20 ms on this kind of machine.
pub(super) const SMALL_JOB_SAMPLES: usize = 4096;

/// Which solver threads run a job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Class {
    /// At most [`SMALL_JOB_SAMPLES`] samples, no cross-validation: the raised-priority thread.
    Small = 0,
    /// The rest: the nice +10 threads.
    Large = 1,
}

/// A calibration request checked against the robot's nominal, ready to run.
#[derive(Clone)]
pub(super) struct Prepared {
    pub(super) options: SolveOptions,
    /// K-fold cross-validation requested with it.
    pub(super) cv: Option<usize>,
    /// Fit only the last this many samples.
    pub(super) window: Option<usize>,
    /// Fit only the samples stored after the robot had stored this many (`--since-version`).
    pub(super) since: Option<u64>,
    /// Why it runs (a request, or drift).
    pub(super) reason: store::Reason,
}

/// One robot's calibrations: at most one waiting for a thread, one running, and one that
/// arrived while it ran.
#[derive(Default)]
pub(super) struct Solving {
    /// In its class's queue, waiting for a thread.
    pub(super) waiting: Option<(Prepared, Waiters)>,
    /// On a solver thread.
    pub(super) running: Option<Waiters>,
    /// Asked for while one was running: it joins the back of the queue when that one ends.
    pub(super) queued: Option<(Prepared, Waiters)>,
}

impl Solving {
    /// Whether nothing is waiting, running or queued.
    fn is_empty(&self) -> bool {
        self.waiting.is_none() && self.running.is_none() && self.queued.is_none()
    }
}

/// One class of solver threads: the channel to them, how many are free, and the robots waiting
/// for one, in order.
pub(super) struct PoolLane {
    pub(super) jobs: Option<mpsc::Sender<Job>>,
    pub(super) idle: usize,
    pub(super) waiting: VecDeque<String>,
}

/// Both classes.
pub(super) struct Pool {
    pub(super) lanes: [PoolLane; 2],
}

impl Pool {
    /// A pool whose threads listen on `small` (one thread) and `large` (`large_threads`).
    pub(super) fn new(
        small: mpsc::Sender<Job>,
        large: mpsc::Sender<Job>,
        large_threads: usize,
    ) -> Pool {
        Pool {
            lanes: [
                PoolLane {
                    jobs: Some(small),
                    idle: 1,
                    waiting: VecDeque::new(),
                },
                PoolLane {
                    jobs: Some(large),
                    idle: large_threads,
                    waiting: VecDeque::new(),
                },
            ],
        }
    }
}

/// Adds a waiter to a slot, or fills it; the newest options win.
fn join(slot: &mut Option<(Prepared, Waiters)>, prepared: Prepared, waiter: (u64, u64)) {
    match slot {
        Some((p, waiters)) => {
            *p = prepared;
            waiters.push(waiter);
        }
        None => *slot = Some((prepared, vec![waiter])),
    }
}

impl Daemon {
    /// A `Calibrate` request: checked once here, then queued, joined to the robot's waiting
    /// calibration, or kept for after its running one.
    pub(super) fn calibrate(
        &mut self,
        client: u64,
        request: u64,
        robot: String,
        options: CalibrateOptions,
    ) -> Outcome {
        let Some(r) = self.store.robots.get(&robot) else {
            return unknown_robot(&robot);
        };
        let window = match options.window {
            Some(0) => {
                return Outcome::Fail(
                    ErrorCode::InvalidArgument,
                    "options.window: 0 samples; give at least 1".into(),
                )
            }
            w => w.map(|w| w.min(usize::MAX as u64) as usize),
        };
        let since = match options.since_version {
            None | Some(0) => None,
            Some(v) => match r.version(v).map(|sv| sv.ever) {
                Some(Some(ever)) => Some(ever),
                Some(None) => {
                    return Outcome::Fail(
                        ErrorCode::InvalidArgument,
                        format!("options.since_version: version {v} was made before the daemon counted samples per version; use options.window"),
                    )
                }
                None => {
                    return Outcome::Fail(
                        ErrorCode::UnknownVersion,
                        format!("options.since_version: robot {robot:?} has no version {v}"),
                    )
                }
            },
        };
        let prepared = match solve_options(&options, &r.nominal) {
            Ok((options, cv)) => Prepared {
                options,
                cv,
                window,
                since,
                reason: store::Reason::Requested,
            },
            Err(e) => return Outcome::Fail(ErrorCode::InvalidArgument, e),
        };
        let s = self.solving.entry(robot.clone()).or_default();
        if s.running.is_some() {
            join(&mut s.queued, prepared, (client, request));
            self.reply(client, request, Reply::Queued { ahead: 0 });
            return Outcome::Later;
        }
        self.enqueue(&robot, prepared, vec![(client, request)]);
        self.dispatch();
        self.tell_places(Some(&robot));
        Outcome::Later
    }

    /// Puts a robot's calibration in its class's queue (or joins the one waiting there).
    pub(super) fn enqueue(&mut self, robot: &str, prepared: Prepared, waiters: Waiters) {
        let samples = self.store.robots.get(robot).map_or(0, |r| {
            r.samples.len().min(prepared.window.unwrap_or(usize::MAX))
        });
        let class = if prepared.cv.is_none() && samples <= SMALL_JOB_SAMPLES {
            Class::Small
        } else {
            Class::Large
        };
        let s = self.solving.entry(robot.to_string()).or_default();
        let fresh = s.waiting.is_none();
        if fresh && waiters.is_empty() {
            // Nobody waits for it (an automatic recalibration).
            s.waiting = Some((prepared.clone(), Vec::new()));
        }
        for w in waiters {
            join(&mut s.waiting, prepared.clone(), w);
        }
        if fresh {
            self.pool.lanes[class as usize]
                .waiting
                .push_back(robot.to_string());
        }
    }

    /// Hands waiting calibrations to free threads, in order.
    pub(super) fn dispatch(&mut self) {
        for class in [Class::Small, Class::Large] {
            while self.pool.lanes[class as usize].idle > 0 {
                let Some(robot) = self.pool.lanes[class as usize].waiting.pop_front() else {
                    break;
                };
                let Some((prepared, waiters)) =
                    self.solving.get_mut(&robot).and_then(|s| s.waiting.take())
                else {
                    continue;
                };
                if self.start_solve(&robot, class, prepared, waiters) {
                    self.pool.lanes[class as usize].idle -= 1;
                }
            }
        }
    }

    /// Sends a job with the robot's samples as they are now; whether a thread took it.
    fn start_solve(
        &mut self,
        robot: &str,
        class: Class,
        prepared: Prepared,
        waiters: Waiters,
    ) -> bool {
        let Some(r) = self.store.robots.get(robot) else {
            self.fail_waiters(waiters, ErrorCode::UnknownRobot, removed(robot));
            return false;
        };
        // The samples since a version: those stored after the robot's count then.
        let since = prepared
            .since
            .map(|e| r.ever.saturating_sub(e).min(usize::MAX as u64) as usize);
        let window = match (prepared.window, since) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        let job = Job {
            robot: robot.to_string(),
            nominal: r.nominal.clone(),
            samples: r.samples.clone(),
            options: prepared.options,
            cv: prepared.cv,
            window,
            policy: r.policy.clone(),
            reason: prepared.reason,
            ever: r.ever,
        };
        let samples = r.samples.len();
        let sent = self.pool.lanes[class as usize]
            .jobs
            .as_ref()
            .is_some_and(|tx| tx.send(job).is_ok());
        if !sent {
            self.fail_waiters(
                waiters,
                ErrorCode::ShuttingDown,
                "the daemon is shutting down".into(),
            );
            return false;
        }
        tracing::info!(robot, samples, ?class, "calibration started");
        self.solving.entry(robot.to_string()).or_default().running = Some(waiters);
        true
    }

    /// A solve of `class` ended: its thread is free, and a calibration asked for meanwhile
    /// joins the back of the queue.
    pub(super) fn solve_ended(&mut self, robot: &str, class: Class) {
        self.pool.lanes[class as usize].idle += 1;
        let queued = self.solving.get_mut(robot).and_then(|s| s.queued.take());
        if let Some((prepared, waiters)) = queued {
            if self.store.robots.contains_key(robot) && !self.shutting_down {
                self.enqueue(robot, prepared, waiters);
            } else {
                self.fail_waiters(waiters, ErrorCode::UnknownRobot, removed(robot));
            }
        }
        if self.solving.get(robot).is_some_and(Solving::is_empty) {
            self.solving.remove(robot);
        }
        self.dispatch();
        self.tell_places(None);
    }

    /// Tells every waiting calibration's waiters its place (`Queued { ahead }`); with `only`,
    /// just that robot's.
    pub(super) fn tell_places(&mut self, only: Option<&str>) {
        let mut tell = Vec::new();
        for lane in &self.pool.lanes {
            for (ahead, robot) in lane.waiting.iter().enumerate() {
                if only.is_some_and(|o| o != robot) {
                    continue;
                }
                if let Some((_, waiters)) = self.solving.get(robot).and_then(|s| s.waiting.as_ref())
                {
                    tell.extend(waiters.iter().map(|&w| (w, ahead as u32)));
                }
            }
        }
        for (robot, s) in &self.solving {
            if only.is_some_and(|o| o != robot) {
                continue;
            }
            if let Some((_, waiters)) = &s.queued {
                tell.extend(waiters.iter().map(|&w| (w, 0)));
            }
        }
        for ((c, q), ahead) in tell {
            self.reply(c, q, Reply::Queued { ahead });
        }
    }

    /// The calibrations of `robot` that have not started are dropped, their waiters told why;
    /// whether one is running.
    pub(super) fn drop_waiting(&mut self, robot: &str, code: ErrorCode, message: &str) -> bool {
        for lane in &mut self.pool.lanes {
            lane.waiting.retain(|r| r != robot);
        }
        let Some(s) = self.solving.get_mut(robot) else {
            return false;
        };
        let mut waiters = Vec::new();
        waiters.extend(s.waiting.take().map(|(_, w)| w).unwrap_or_default());
        waiters.extend(s.queued.take().map(|(_, w)| w).unwrap_or_default());
        let running = s.running.is_some();
        if !running {
            self.solving.remove(robot);
        }
        self.fail_waiters(waiters, code, message.to_string());
        self.tell_places(None);
        running
    }

    /// Shutdown: no more jobs; what has not started is answered `ShuttingDown`.
    pub(super) fn close_pool(&mut self) {
        for lane in &mut self.pool.lanes {
            lane.jobs = None;
        }
        let robots: Vec<String> = self.solving.keys().cloned().collect();
        for robot in robots {
            self.drop_waiting(
                &robot,
                ErrorCode::ShuttingDown,
                "the daemon is shutting down; ask again once it is back",
            );
        }
    }

    fn fail_waiters(&mut self, waiters: Waiters, code: ErrorCode, message: String) {
        for (c, q) in waiters {
            self.error(c, q, code, message.clone());
        }
    }
}

fn removed(robot: &str) -> String {
    format!("robot {robot:?} was removed")
}
