//! Drift watch, on the loop: check batches scored against the robot's current model, the
//! accuracy record and the health state they feed, the events published on
//! [`wire::EVENTS_SERVICE`], the robot's policy (threshold, retention, automatic
//! recalibration), and `clear-samples`.
//!
//! The path of a check batch: `push --check` sets [`wire::FLAG_CHECK`]; `ingest.rs` checks it
//! like any batch and stages it as a check record on the journal's lane; once durable and
//! acknowledged, `durability.rs` hands its samples to [`Daemon::checked`] here, which scores
//! them (`engine::drift`), updates the robot's drift test, writes the accuracy point on the
//! models' lane, and on a change of state publishes an event and, if the policy says so, queues
//! a recalibration on the recent window. That recalibration's result becomes current only if it
//! beats the current version on the robot's recent checks, which no fit ever uses
//! ([`Daemon::adopt_drift_version`]).
//!
//! Why the test's state is kept with every point rather than recomputed: a restart replays the
//! points as they were written, so the state after it is the state before it, whatever the
//! parameters are now.
//!
//! May call: the store, the engine's drift scoring (cheap: one forward kinematics per check
//! sample), the solver pool (to queue a recalibration) and the reply path.

use super::*;
use crate::engine::drift::{score_checks, DriftParams, HealthState};
use poe_calib_proto::wire::{AccuracyPoint, Event, EventKind, Health};
use poe_calib_proto::Sample;
use store::{health_state, now_unix, state_name, Reason, RobotPolicy};

/// Most check batches an automatic recalibration is judged on: the most recent ones since the
/// robot turned drifting.
const JUDGE_BATCHES: usize = 3;

/// Slack of retention: a robot keeping `keep` samples is trimmed when it holds this many more
/// (a fraction of `keep`, at least 1024), so that a trim record is not written per batch. Fits
/// use only the last `keep` meanwhile.
fn trim_slack(keep: u64) -> u64 {
    (keep / 8).max(1024)
}

/// The daemon's event publisher and the event it notifies watchers with.
pub(super) struct Events {
    publisher: Publisher<ipc::Service, [u8], ()>,
    notifier: Notifier<ipc::Service>,
    _service: BytesService,
    _event: services::EventService,
}

impl Events {
    /// Opens the event service; `None` (and a warning) when iceoryx2 refuses it: drift watch
    /// then runs without events.
    pub(super) fn open(node: &Node<ipc::Service>) -> Option<Events> {
        let open = || -> Result<Events, String> {
            let service = services::open_events(node)?;
            let event = services::open_events_event(node)?;
            let publisher = service
                .publisher_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(|e| format!("events publisher: {e:?}"))?;
            let notifier = event
                .notifier_builder()
                .create()
                .map_err(|e| format!("events notifier: {e:?}"))?;
            Ok(Events {
                publisher,
                notifier,
                _service: service,
                _event: event,
            })
        };
        match open() {
            Ok(e) => Some(e),
            Err(e) => {
                tracing::warn!(error = %e, "no event service: drift watch runs without events");
                None
            }
        }
    }

    fn send(&self, event: &Event) {
        let Ok(bytes) = codec::encode(event) else {
            return;
        };
        let sent = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map(|s| s.write_from_slice(&bytes))
            .map_err(|e| format!("{e:?}"))
            .and_then(|s| s.send().map_err(|e| format!("{e:?}")));
        if let Err(e) = sent {
            tracing::debug!(error = %e, "an event could not be published");
        }
        let _ = self.notifier.notify();
    }
}

/// The drift test's parameters for a robot's current version, or `None` while it is
/// uncalibrated (no fit to compare with).
fn params(r: &store::RobotStore) -> Option<DriftParams> {
    if r.current == 0 {
        return None;
    }
    let fit = r.version(r.current)?.rms_position?;
    let mut p = DriftParams::from_fit(fit);
    if let Some(t) = r.policy.threshold {
        p = DriftParams::with_threshold(p.expected_rms, t.max(p.expected_rms * 1.0001));
    }
    Some(p)
}

/// The current model of a robot, parsed from its stored JSON.
fn current_model(r: &store::RobotStore) -> Option<PoeModel> {
    let v = r.version(r.current)?;
    parse_model(&v.model, "stored model").ok()
}

/// A robot's health, as `status` reports it.
pub(super) fn health(r: &store::RobotStore) -> Health {
    let last = r.accuracy.back().filter(|p| p.version == r.current);
    Health {
        state: state_name(r.health_state()).to_string(),
        check_rms: last.map(|p| p.rms),
        check_max: last.map(|p| p.max),
        threshold: params(r).map(|p| p.threshold),
        checked_version: last.map(|p| p.version),
        last_check: r.accuracy.back().map(|p| wire::iso_utc(p.unix)),
        checks: r.checks_of_current,
    }
}

impl Daemon {
    /// Publishes an event about `robot` to every watcher.
    pub(super) fn publish(&self, robot: &str, kind: EventKind) {
        if let Some(e) = &self.events {
            e.send(&Event {
                robot: robot.to_string(),
                unix: now_unix(),
                kind,
            });
        }
    }

    /// A check batch of `robot` is durable: scored against the current model, added to the
    /// accuracy record (its point written on the models' lane), and fed to the drift test.
    pub(super) fn checked(&mut self, robot: &str, samples: &[Sample]) {
        let Some(r) = self.store.robots.get_mut(robot) else {
            return;
        };
        let Some(model) = current_model(r) else {
            return;
        };
        let score = score_checks(&model, samples);
        let before = r.health_state();
        let mut detector = r.detector;
        let params = params(r);
        let change = params.and_then(|p| detector.update(&p, &score));
        let threshold = params.map_or(f64::NAN, |p| p.threshold);
        let point = AccuracyPoint {
            unix: now_unix(),
            version: r.current,
            count: score.count,
            rms: score.rms,
            max: score.max,
            mean: score.mean,
            rotation_rms: score.rotation_rms,
            state: state_name(health_state(r.current, &detector)).to_string(),
        };
        let record = r.point_record(&point, &detector);
        let incarnation = r.incarnation();
        r.apply_point(point, detector);
        self.commit(
            Lane::Models,
            vec![Change {
                robot: robot.to_string(),
                incarnation,
                record: Arc::new(record),
                kind: ChangeKind::Point,
            }],
            Vec::new(),
        );
        if let Some(to) = change {
            tracing::info!(
                robot,
                from = state_name(before),
                to = state_name(to),
                check_rms = score.rms,
                threshold,
                "health changed"
            );
            self.publish(
                robot,
                EventKind::Health {
                    from: state_name(before).into(),
                    to: state_name(to).into(),
                    check_rms: score.rms,
                    threshold,
                },
            );
        }
        // A drifting robot is recalibrated when it turns drifting, and again at a later check
        // once it has stored new samples since the last attempt (an attempt that found too few
        // samples, or whose result was kept back, is retried on fresh data, not on the same).
        let ever = self.store.robots.get(robot).map_or(0, |r| r.ever);
        let tried = self.auto_tried.get(robot).copied();
        if detector.state == HealthState::Drifting
            && (change == Some(HealthState::Drifting) || tried.is_some_and(|t| ever > t))
        {
            self.drifted(robot);
        }
    }

    /// The robot turned drifting: with automatic recalibration on and enough samples, a
    /// calibration on its recent window is queued (nobody waits for its reply).
    fn drifted(&mut self, robot: &str) {
        let Some(r) = self.store.robots.get(robot) else {
            return;
        };
        let policy = r.policy.clone();
        if !policy.auto_recalibrate {
            return;
        }
        self.auto_tried.insert(robot.to_string(), r.ever);
        let have = r.samples.len() as u64;
        if have < policy.min_samples {
            let reason = format!(
                "not recalibrated: {have} samples stored, the policy needs {} (push more, or lower --min-samples)",
                policy.min_samples
            );
            tracing::info!(robot, %reason, "drifting");
            self.publish(robot, EventKind::RecalibrationKept { reason });
            return;
        }
        let options = CalibrateOptions {
            window: Some(policy.window),
            ..Default::default()
        };
        let prepared = match solve_options(&options, &r.nominal) {
            Ok((options, cv)) => Prepared {
                options,
                cv,
                window: Some(policy.window as usize),
                since: None,
                reason: Reason::Drift,
            },
            Err(e) => {
                tracing::error!(robot, error = %e, "automatic recalibration options");
                return;
            }
        };
        tracing::info!(
            robot,
            window = policy.window,
            "drifting: recalibrating on the recent window"
        );
        let s = self.solving.entry(robot.to_string()).or_default();
        if s.running.is_some() {
            if s.queued.is_none() {
                s.queued = Some((prepared, Vec::new()));
            }
            return;
        }
        self.enqueue(robot, prepared, Vec::new());
        self.dispatch();
    }

    /// Whether an automatic recalibration's `model` should become current: it must beat the
    /// current version on the robot's most recent checks (never fitted). `Err` says why not.
    pub(super) fn adopt_drift_version(&self, robot: &str, model: &PoeModel) -> Result<(), String> {
        let r = self
            .store
            .robots
            .get(robot)
            .ok_or("the robot was removed")?;
        let current = current_model(r).ok_or("the current model does not parse")?;
        // The checks since the robot turned drifting (the batch that turned it first): they
        // show the robot as it is now. Points and check batches are recorded in step, one each
        // per check batch, so the last points' states name the last batches.
        let since = r
            .accuracy
            .iter()
            .rev()
            .take_while(|p| p.state == "drifting")
            .count();
        let recent: Vec<Sample> = r
            .checks
            .iter()
            .rev()
            .take(since.clamp(1, JUDGE_BATCHES))
            .flat_map(|b| b.iter().cloned())
            .collect();
        if recent.is_empty() {
            return Err("no checks to judge it on".into());
        }
        let (new, old) = (
            score_checks(model, &recent),
            score_checks(&current, &recent),
        );
        if new.rms < old.rms {
            Ok(())
        } else {
            Err(format!(
                "kept version {}: the recalibration's check RMS {:.4} is not below the current one's {:.4} on the last {} check samples",
                r.current,
                new.rms,
                old.rms,
                recent.len()
            ))
        }
    }

    /// `policy`: changes the robot's drift-watch policy, durably (answered once written).
    pub(super) fn set_policy(
        &mut self,
        client: u64,
        request: u64,
        robot: &str,
        change: &wire::Policy,
    ) -> Outcome {
        let Some(r) = self.store.robots.get(robot) else {
            return unknown_robot(robot);
        };
        let policy = match r.policy.changed(change) {
            Ok(p) => p,
            Err(e) => return Outcome::Fail(ErrorCode::InvalidArgument, e),
        };
        let change = Change {
            robot: robot.to_string(),
            incarnation: r.incarnation(),
            record: Arc::new(r.policy_record(&policy)),
            kind: ChangeKind::Policy(policy),
        };
        self.commit(
            Lane::Models,
            vec![change],
            vec![(client, request, Reply::Done)],
        );
        Outcome::Later
    }

    /// `clear-samples`: drops every fitting sample the robot holds now, durably (answered once
    /// written); its versions, checks and accuracy record stay.
    pub(super) fn clear_samples(&mut self, client: u64, request: u64, robot: &str) -> Outcome {
        let Some(r) = self.store.robots.get(robot) else {
            return unknown_robot(robot);
        };
        let count = r.samples.len() as u64;
        let change = Change {
            robot: robot.to_string(),
            incarnation: r.incarnation(),
            record: Arc::new(r.trim_record(count)),
            kind: ChangeKind::Trim(count),
        };
        self.commit(
            Lane::Batches,
            vec![change],
            vec![(client, request, Reply::Done)],
        );
        Outcome::Later
    }

    /// Retention, at housekeeping: each robot with `keep` that holds more than `keep` plus
    /// the slack has its oldest samples trimmed, durably.
    pub(super) fn retain(&mut self) {
        let mut trims = Vec::new();
        for (name, r) in &self.store.robots {
            let Some(keep) = r.policy.keep else { continue };
            let have = r.samples.len() as u64;
            if have > keep + trim_slack(keep) {
                let count = have - keep;
                trims.push(Change {
                    robot: name.clone(),
                    incarnation: r.incarnation(),
                    record: Arc::new(r.trim_record(count)),
                    kind: ChangeKind::Trim(count),
                });
            }
        }
        if !trims.is_empty() {
            self.commit(Lane::Batches, trims, Vec::new());
        }
    }

    /// `accuracy`: the robot's accuracy record.
    pub(super) fn accuracy(&self, robot: &str) -> Outcome {
        match self.store.robots.get(robot) {
            Some(r) => Outcome::Answer(Reply::Accuracy {
                points: r.accuracy.iter().cloned().collect(),
            }),
            None => unknown_robot(robot),
        }
    }
}

/// The samples a fit uses: the last `window` of `all`, and no more than the policy keeps.
pub(super) fn fit_window(
    mut all: Vec<Sample>,
    window: Option<usize>,
    policy: &RobotPolicy,
) -> Vec<Sample> {
    let keep = policy.keep.map(|k| k as usize);
    let n = match (window, keep) {
        (Some(w), Some(k)) => w.min(k),
        (Some(n), None) | (None, Some(n)) => n,
        (None, None) => return all,
    };
    if all.len() > n {
        all.drain(..all.len() - n);
    }
    all
}
