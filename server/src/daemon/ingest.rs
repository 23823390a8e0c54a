//! Ingest: one pass over every client's batch queue, round-robin with a per-client budget,
//! interleaved with requests, solver results and durable acknowledgements so that none waits for
//! a whole pass; and the validation of one batch (version, sender, tag, robot, joint count,
//! records, duplicates, the robot's bound) before it is taken into memory and staged for the
//! journal.
//!
//! May call: the store (in memory only: staging), the reply path and [`super::durability`]'s
//! commit. Writes nothing to disk itself.

use super::*;

impl Daemon {
    /// One round-robin pass over the clients' batch services with a per-client budget; the
    /// batches taken are appended, each touched robot is synced once, then all are answered.
    pub(super) fn drain_batches(
        &mut self,
        control: &Subscriber<ipc::Service, [u8], ()>,
        workers: &mpsc::Receiver<WorkerMsg>,
    ) -> bool {
        let mut pass = Pass::default();
        let mut any = false;
        let ids: Vec<u64> = self.order.iter().copied().collect();
        for (k, id) in ids.into_iter().enumerate() {
            // Requests, solver results and durable acknowledgements do not wait for a whole
            // pass over every client's batches.
            if k > 0 {
                self.drain_control(control);
                // Every client's request queue is looked at when a client signalled a request,
                // and otherwise once per eight batch clients, not after each (that made a pass
                // over n clients n^2 empty receives: a tenth of ingest at 32 robots).
                if self.request_signalled() || k % 8 == 0 {
                    self.drain_requests();
                }
                self.drain_workers(workers);
                self.release_acks();
            }
            // Admission control: while a small calibration is queued, running or waiting to be
            // durable, each client gets one batch per turn, so the loop comes back to the
            // solve's progress and reply (and its version's commit) sooner; acknowledgements
            // slow down before the calibration does.
            let budget = if self.calibration_pending() {
                1
            } else {
                self.cfg.batch_budget
            };
            any |= self.client_turn(id, budget, &mut pass);
        }
        self.commit_pass(pass);
        // Rotate so that the next pass starts with another client.
        if let Some(first) = self.order.pop_front() {
            self.order.push_back(first);
        }
        any
    }

    /// One client's turn: up to `budget` of its batches, ingested into `pass`. Whether it had
    /// any.
    fn client_turn(&mut self, id: u64, budget: usize, pass: &mut Pass) -> bool {
        let mut any = false;
        for _ in 0..budget {
            let Some(c) = self.clients.get_mut(&id) else {
                break;
            };
            let sample = match c.batch.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(client = %ClientId(id), error = ?e, "batch receive failed");
                    break;
                }
            };
            any = true;
            // Only the node that said Hello publishes the client's batches: another process that
            // opens the service (its name holds the client id) and replays a batch it recorded
            // is dropped, unanswered (its tag would hold: it is the client's).
            let from = sample.header().publisher_id();
            if !of_hello_node(&mut c.batch_port, c.node, from, |f| {
                c.batch_svc.dynamic_config().list_publishers(f)
            }) {
                drop(sample);
                if let Some(more) = self.warn_spoofed_batch.admit(Instant::now()) {
                    tracing::warn!(
                        client = %ClientId(id),
                        suppressed_since_last = more,
                        "a batch for a client from another process dropped"
                    );
                }
                continue;
            }
            let header = *sample.user_header();
            let (reply, pending) = self.ingest(id, &header, sample.payload(), &mut pass.touched);
            drop(sample);
            match &reply {
                Reply::BatchRejected {
                    code: ErrorCode::Unauthorized,
                    ..
                } => self.rewelcome(id),
                Reply::BatchAck { .. } => {
                    if let Some(c) = self.clients.get_mut(&id) {
                        c.authentic = true;
                    }
                }
                _ => {}
            }
            match pending {
                // A retransmission of a batch still being written: answered with that write
                // (acknowledged if it succeeds, rejected if it fails).
                Some(gen) => self.late_acks.push((gen, id, 0, reply)),
                None => pass.answers.push((id, reply)),
            }
        }
        any
    }

    /// Durable before acknowledged: the pass's logs go to the writer as one generation, and its
    /// acknowledgements wait for it (rejections need no durability and go now).
    fn commit_pass(&mut self, pass: Pass) {
        let mut waiting = Vec::new();
        for (id, reply) in pass.answers {
            if matches!(reply, Reply::BatchAck { .. }) {
                waiting.push((id, 0, reply));
            } else {
                self.reply(id, 0, reply);
            }
        }
        if !waiting.is_empty() {
            self.commit(Lane::Batches, pass.touched, waiting);
        }
    }

    /// Ingests one batch of `client`: refused whole (and why), a duplicate (acknowledged, now or
    /// with the write of its first copy), or new: taken into memory and its journal record
    /// staged in `touched`, to be acknowledged once durable. Returns the reply and, for a batch
    /// still being written, that write's generation.
    pub(super) fn ingest(
        &mut self,
        client: u64,
        h: &BatchHeader,
        records: &[SampleRecord],
        touched: &mut Vec<Change>,
    ) -> (Reply, Option<u64>) {
        let sequence = h.sequence;
        let admitted = check_header(h, records).and_then(|robot| {
            if !self.store.robots.contains_key(&robot) {
                // Not counted: there is no robot to count it under.
                return Err(Refusal(
                    ErrorCode::UnknownRobot,
                    format!("batch {sequence}: no robot named {robot:?} is registered"),
                ));
            }
            let checked = self.check_batch(client, h, records, &robot);
            if checked.is_err() {
                *self.rejected.entry(robot.clone()).or_default() += 1;
            }
            checked.map(|a| (robot, a))
        });
        match admitted {
            Err(Refusal(code, message)) => (
                Reply::BatchRejected {
                    sequence,
                    code,
                    message,
                },
                None,
            ),
            Ok((_, Admitted::Duplicate(reply, gen))) => (reply, gen),
            Ok((robot, Admitted::New { record, digest })) => {
                self.stage_batch(client, h, records, robot, record, digest, touched)
            }
        }
    }

    /// The checks of a batch for a registered robot: its tag, joint count, sequence (a
    /// retransmission is a duplicate), every record, and the robot's bound.
    fn check_batch(
        &mut self,
        client: u64,
        h: &BatchHeader,
        records: &[SampleRecord],
        robot: &str,
    ) -> Result<Admitted, Refusal> {
        let sequence = h.sequence;
        let max = self.cfg.max_samples_per_robot;
        let r = self
            .store
            .robots
            .get_mut(robot)
            .expect("a registered robot (checked in ingest)");
        // The tag, under the robot's key for this client's session, covers the whole header and
        // every record: a batch recorded for another client or session, or changed, fails it.
        // Its content digest is that of the journal record the batch would be stored as, made
        // here once and used again for deduplication and the commit.
        let check = h.flags & wire::FLAG_CHECK != 0;
        let record = journal_record(r.incarnation(), client, h, records);
        let digest = store::record_digest(&record);
        let authentic = self.clients.get(&client).is_some_and(|c| {
            self.keys
                .mac(robot, &r.verifier)
                .is_some_and(|k| k.verify_batch_digest(&c.session, client, h, digest))
        });
        if !authentic {
            if let Some(more) = self.warn_credential.admit(Instant::now()) {
                tracing::warn!(
                    client = %ClientId(client),
                    robot = %robot,
                    suppressed_since_last = more,
                    "batch refused: wrong credential"
                );
            }
            return Err(Refusal(
                ErrorCode::Unauthorized,
                format!("batch {sequence}: {}", unauthorised_message(robot, &h.tag)),
            ));
        }
        if h.n_joints as usize != r.nominal.dof() {
            return Err(Refusal(
                ErrorCode::JointCount,
                format!(
                    "batch {sequence}: samples have {} joints but robot {robot:?} has {}",
                    h.n_joints,
                    r.nominal.dof()
                ),
            ));
        }
        if let Some(dup) = retransmission(r, client, h, robot)? {
            return Ok(dup);
        }
        // Every record is checked before any is stored (the decoded samples are not kept: the
        // store holds the compact records).
        for (i, rec) in records.iter().enumerate() {
            if let Err(e) = rec.to_sample(i, r.nominal.dof()) {
                return Err(Refusal(
                    ErrorCode::InvalidSample,
                    format!("batch {sequence}: {e}; nothing of the batch was stored"),
                ));
            }
        }
        let held = r.samples.len() + r.pending_samples;
        // Checks are not fitting samples: a robot keeps its recent ones only.
        if !check && held + records.len() > max {
            return Err(Refusal(
                ErrorCode::StoreFull,
                format!(
                    "batch {sequence}: robot {robot:?} holds {held} samples and its bound is {max}; nothing of the batch was stored",
                ),
            ));
        }
        Ok(Admitted::New { record, digest })
    }

    /// Takes a checked new batch into memory (unless the same samples are stored already) and
    /// stages its journal record in `touched`.
    #[allow(clippy::too_many_arguments)]
    fn stage_batch(
        &mut self,
        client: u64,
        h: &BatchHeader,
        records: &[SampleRecord],
        robot: String,
        record: Vec<u8>,
        digest: u64,
        touched: &mut Vec<Change>,
    ) -> (Reply, Option<u64>) {
        let sequence = h.sequence;
        let digest = store::dedup_digest(&record, digest);
        let gen = self.next_gen[Lane::Batches as usize];
        let r = self
            .store
            .robots
            .get_mut(&robot)
            .expect("checked in check_batch");
        let total = (r.samples.len() + r.pending_samples) as u64;
        let duplicate = Reply::BatchAck {
            sequence,
            stored: h.count,
            total,
            duplicate: true,
        };
        let incarnation = r.incarnation();
        let allow_repeat = h.flags & wire::FLAG_REPEAT != 0;
        let record = match r.stage_unique_record(
            client,
            sequence,
            record,
            digest,
            records.len(),
            gen,
            allow_repeat,
        ) {
            Some(store::Staged::New(rec)) => rec,
            // The same samples are stored already (a retried push, the same file again, from
            // any process): answered as a duplicate once that copy is durable.
            Some(store::Staged::Held(g)) => return (duplicate, g),
            None => unreachable!("stored and pending batches were answered above"),
        };
        touched.push(Change {
            robot,
            incarnation,
            record: Arc::new(record),
            kind: ChangeKind::Batch {
                client,
                sequence,
                count: records.len(),
                digest,
            },
        });
        (
            Reply::BatchAck {
                sequence,
                stored: h.count,
                total: total + records.len() as u64,
                duplicate: false,
            },
            None,
        )
    }
}

/// The journal record a batch would be stored as: a check record for a batch of checks.
fn journal_record(
    incarnation: u64,
    client: u64,
    h: &BatchHeader,
    records: &[SampleRecord],
) -> Vec<u8> {
    let make = if h.flags & wire::FLAG_CHECK != 0 {
        store::check_record
    } else {
        store::batch_record
    };
    make(
        incarnation,
        client,
        h.sequence,
        h.n_joints as usize,
        records,
    )
}

/// What one pass over the clients' batches took: the answers, and the changes to commit.
#[derive(Default)]
struct Pass {
    answers: Vec<(u64, Reply)>,
    touched: Vec<Change>,
}

/// Why a batch is refused, whole.
struct Refusal(ErrorCode, String);

/// A batch that passed its checks.
enum Admitted {
    /// A retransmission: its reply, and the generation of its first copy's write if that is
    /// still in flight.
    Duplicate(Reply, Option<u64>),
    /// New samples, with the journal record they would be stored as and its digest.
    New { record: Vec<u8>, digest: u64 },
}

/// A retransmission: stored already (acknowledged now), or still being written (answered with
/// that write); `None` for a new sequence. Sequence 0 and sequences too far below the highest
/// stored cannot be told from retransmissions and are refused.
fn retransmission(
    r: &mut store::RobotStore,
    client: u64,
    h: &BatchHeader,
    robot: &str,
) -> Result<Option<Admitted>, Refusal> {
    let sequence = h.sequence;
    let duplicate = Reply::BatchAck {
        sequence,
        stored: h.count,
        total: (r.samples.len() + r.pending_samples) as u64,
        duplicate: true,
    };
    match r.seen(client, sequence) {
        _ if sequence == 0 => {
            return Err(Refusal(
                ErrorCode::InvalidSequence,
                "batch 0: sequences start at 1; nothing of the batch was stored".into(),
            ))
        }
        Seen::Stored => return Ok(Some(Admitted::Duplicate(duplicate, None))),
        Seen::Unknown => {
            return Err(Refusal(
                ErrorCode::InvalidSequence,
                format!(
                    "batch {sequence}: more than {} below the highest sequence this client stored for robot {robot:?}, \
                     so it cannot be told from a retransmission; nothing of the batch was stored",
                    store::DEDUP_WINDOW
                ),
            ))
        }
        Seen::New => {}
    }
    Ok(r.pending_gen(client, sequence)
        .map(|g| Admitted::Duplicate(duplicate, Some(g))))
}

/// The checks of a batch's header that need no robot: protocol version, flags, the robot's
/// name and the record count. Returns the robot's name.
fn check_header(h: &BatchHeader, records: &[SampleRecord]) -> Result<String, Refusal> {
    let sequence = h.sequence;
    if h.version != PROTOCOL_VERSION {
        return Err(Refusal(
            ErrorCode::UnsupportedVersion,
            format!(
                "batch {sequence}: protocol version {} (daemon speaks {PROTOCOL_VERSION})",
                h.version
            ),
        ));
    }
    if h.flags & !(wire::FLAG_REPEAT | wire::FLAG_CHECK) != 0 || h.reserved != 0 {
        return Err(Refusal(
            ErrorCode::Malformed,
            format!(
                "batch {sequence}: header flags {:#x} / reserved {:#x} must be 0",
                h.flags, h.reserved
            ),
        ));
    }
    let robot = h
        .robot()
        .map_err(|e| Refusal(ErrorCode::Malformed, format!("batch {sequence}: {e}")))?
        .to_string();
    if h.count as usize != records.len()
        || records.is_empty()
        || records.len() > wire::MAX_BATCH_SAMPLES
    {
        return Err(Refusal(
            ErrorCode::Malformed,
            format!(
                "batch {sequence}: header count {} but {} records (1 to {})",
                h.count,
                records.len(),
                wire::MAX_BATCH_SAMPLES
            ),
        ));
    }
    Ok(robot)
}

impl Daemon {
    /// Whether a client signalled a request since the last look ([`wire::WAKE_REQUEST`]). Takes
    /// every pending wake-up; one of another kind sets [`Daemon::woken`], so the loop does not
    /// sleep on a notification it consumed here.
    pub(super) fn request_signalled(&mut self) -> bool {
        let (mut request, mut other) = (false, false);
        let _ = self.wake.try_wait(|a| {
            if a.id.as_value() == wire::WAKE_REQUEST {
                request = true;
            } else {
                other = true;
            }
        });
        self.woken |= other;
        request
    }

    /// Whether a small calibration (the kind a robot's control software waits on, see
    /// [`super::pool`]) is queued, running, or waiting for its version to be durable. A large
    /// solve does not slow ingest down: it takes seconds whatever ingest does, and its threads
    /// already yield the CPU (nice +10).
    pub(super) fn calibration_pending(&self) -> bool {
        let small = &self.pool.lanes[Class::Small as usize];
        !small.waiting.is_empty()
            || small.idle == 0
            || self.pending_acks[Lane::Models as usize]
                .iter()
                .any(|a| matches!(a.3, Reply::Calibrated { .. }))
    }
}
