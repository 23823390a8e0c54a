//! The client library robot processes link: connects to a daemon's namespace, pushes
//! measurement batches (acknowledged once durable) and runs calibrations.
//!
//! A client owns three services named by its random id: its batch service (it publishes),
//! its reply service and reply event (it listens). It publishes requests on the shared control
//! service and signals the daemon's wake-up event after every publish. Batches stay in memory
//! until acknowledged and are retransmitted, preceded by a `Hello`, whenever no answer came in
//! time: across a daemon restart the daemon re-opens the client's services on that `Hello` and
//! deduplicates by sequence number, so every sample is stored exactly once.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use poe_calib_proto::formats::{model_to_json, parse_model};
use poe_calib_proto::services::{self, BatchService, BytesService, EventService};
use poe_calib_proto::wait::Waiter;
use poe_calib_proto::wire::{
    self, codec, BatchHeader, CalibrateOptions, Credential, Envelope, ErrorCode, MacKey, Namespace,
    PublicKey, Reply, ReplyEnvelope, Request, SampleRecord, SessionId, Status, VersionInfo,
    PROTOCOL_VERSION,
};
use poe_calib_proto::{PoeModel, Sample};
use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::time::{Duration, Instant};

/// What can go wrong in a client call.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// An iceoryx2 resource could not be created or used.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// No answer in time (is the daemon running in this namespace?).
    #[error(
        "timed out after {0:?} waiting for {1} (is `poe-calib serve` running in this namespace?)"
    )]
    Timeout(Duration, &'static str),
    /// The daemon refused a request.
    #[error("daemon: {message} ({code:?})")]
    Daemon {
        /// The error code.
        code: ErrorCode,
        /// The daemon's reason.
        message: String,
    },
    /// The daemon rejected a batch; nothing of it was stored.
    #[error("batch {sequence} rejected: {message} ({code:?})")]
    Rejected {
        /// The batch's sequence number.
        sequence: u64,
        /// The error code.
        code: ErrorCode,
        /// The reason, naming sample and field.
        message: String,
    },
    /// Invalid arguments, caught before sending.
    #[error("{0}")]
    Invalid(String),
    /// An answer that does not fit the request.
    #[error("protocol: {0}")]
    Protocol(String),
}

/// Timing of a client. Durations, not counts.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// How long a call waits for the daemon's answer before [`ClientError::Timeout`].
    pub timeout: Duration,
    /// How long an unacknowledged batch waits before it is sent again.
    pub retransmit_after: Duration,
}

/// How long a client waits for its first `Welcome` before it says `Hello` again (then twice as
/// long each time, up to the usual resend interval).
const HELLO_RESEND: Duration = Duration::from_millis(100);

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            timeout: Duration::from_secs(30),
            retransmit_after: Duration::from_millis(1000),
        }
    }
}

/// A batch acknowledgement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchAck {
    /// The batch's sequence number.
    pub sequence: u64,
    /// Samples in it.
    pub stored: u32,
    /// The robot's stored samples after it.
    pub total: u64,
    /// The daemon held these samples already (a retransmission, or the same samples pushed
    /// before by any client) and did not store them again.
    pub duplicate: bool,
}

/// What a waiting calibration hears before its result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SolveProgress {
    /// Waiting for a solver thread: `ahead` calibrations start before it.
    Queued {
        /// Calibrations that start before this one (0: it is next).
        ahead: u32,
    },
    /// The solver finished an iteration.
    Iteration {
        /// Iteration (1-based).
        iteration: u32,
        /// Cost after it.
        cost: f64,
    },
}

/// A calibration's result.
#[derive(Clone, Debug)]
pub struct Calibrated {
    /// The new (now current) model version.
    pub version: u32,
    /// The calibrated model.
    pub model: PoeModel,
    /// The full solve report, as JSON.
    pub report: serde_json::Value,
}

struct PendingBatch {
    robot: String,
    /// Signs the batch (its tag is made at each send, for the session of that moment).
    credential: Credential,
    /// The session of the last send's tag: a batch refused as unauthentic under an older
    /// session than the current one (the daemon restarted) is sent again, not failed.
    signed: Option<SessionId>,
    /// Sent with `FLAG_REPEAT`: stored even if the same samples are.
    repeat: bool,
    /// Sent with `FLAG_CHECK`: check measurements.
    check: bool,
    n_joints: usize,
    samples: Vec<Sample>,
    sent_at: Option<Instant>,
}

struct Inner {
    node: Node<ipc::Service>,
    id: u64,
    opts: ClientOptions,
    /// On the shared control service: `Hello` only.
    control: Publisher<ipc::Service, [u8], ()>,
    /// On this client's own request service: every other request.
    requests: Publisher<ipc::Service, [u8], ()>,
    wake: Notifier<ipc::Service>,
    batch: Publisher<ipc::Service, [SampleRecord], BatchHeader>,
    replies: Subscriber<ipc::Service, [u8], ()>,
    listener: Listener<ipc::Service>,
    /// The idle wait on `listener`, which looks again shortly after a wake-up (a link may
    /// deliver a reply's notification ahead of the reply).
    waiter: Waiter,
    _services: (
        BytesService,
        EventService,
        BatchService,
        BytesService,
        EventService,
        BytesService,
    ),
    next_request: u64,
    next_sequence: u64,
    last_hello: Instant,
    unacked: BTreeMap<u64, PendingBatch>,
    resolved: HashMap<u64, Result<BatchAck, ClientError>>,
    answers: HashMap<u64, VecDeque<Reply>>,
    /// Requests a call is waiting for; replies to any other (a call that timed out) are dropped.
    waiting: std::collections::HashSet<u64>,
    /// The daemon's public key and this client's session, from the latest `Welcome`.
    daemon_key: PublicKey,
    session: SessionId,
    /// Robot MAC keys by credential, for `daemon_key` (an X25519 each, so made once).
    mac_keys: HashMap<[u8; 16], Option<MacKey>>,
}

/// A connection to a daemon. Not `Send` (iceoryx2 ports are not): make one per thread.
///
/// ```
/// use poe_calib_client::{paper_dataset, Client};
/// use poe_calib_proto::{builtin, wire::{CalibrateOptions, Namespace}};
/// # use std::sync::{atomic::AtomicBool, Arc};
/// # let ns = Namespace::new(&format!("doc{}", std::process::id()))?;
/// # let dir = tempfile::tempdir()?;
/// # let stop = Arc::new(AtomicBool::new(false));
/// # let cfg = poe_calib_server::DaemonConfig::new(ns.clone(), dir.path().into());
/// # let daemon = { let stop = stop.clone(); std::thread::spawn(move || poe_calib_server::run(cfg, stop)) };
/// // With `poe-calib serve --namespace NS` running (here: embedded in this process):
/// let client = Client::connect(&ns)?;
/// let robot = client.register_robot("arm-1", &builtin::puma560_nominal())?;
/// let data = paper_dataset(20, 1);
/// robot.push(&data.samples)?; // returns once the samples are durable
/// let result = robot.calibrate(&CalibrateOptions::default(), |iteration, cost| {
///     println!("iteration {iteration}: cost {cost:.3}");
/// })?;
/// assert_eq!(result.version, 1);
/// assert!(result.model.zero_pose_distance(&builtin::puma560_actual()) < 2.0);
/// # drop(robot);
/// # drop(client);
/// # poe_calib_server::stop(&ns, &stop);
/// # daemon.join().unwrap()?;
/// # ns.remove_leftovers();
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct Client {
    inner: RefCell<Inner>,
}

/// A handle on one registered robot. It carries the robot's [`Credential`] when it has one
/// (from [`Client::register_robot`] or [`Robot::with_credential`]); without it, reads work and
/// the daemon refuses changes ([`ErrorCode::Unauthorized`]).
pub struct Robot<'a> {
    client: &'a Client,
    name: String,
    n_joints: usize,
    credential: Credential,
    repeat: bool,
    /// Pushes check measurements ([`wire::FLAG_CHECK`]).
    check: bool,
}

fn ipc_err<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ClientError {
    move |e| ClientError::Ipc(format!("{what}: {e:?}"))
}

impl Client {
    /// Connects to the daemon serving `namespace` with default timing.
    pub fn connect(namespace: &Namespace) -> Result<Client, ClientError> {
        Self::connect_with(namespace, ClientOptions::default())
    }

    /// Connects with explicit timing; waits up to `opts.timeout` for the daemon's welcome.
    pub fn connect_with(namespace: &Namespace, opts: ClientOptions) -> Result<Client, ClientError> {
        let cfg = namespace.config().map_err(ClientError::Ipc)?;
        // The runtime directory is the user's own (0700), as the daemon requires.
        let mut dirs = std::fs::DirBuilder::new();
        dirs.recursive(true);
        #[cfg(unix)]
        std::os::unix::fs::DirBuilderExt::mode(&mut dirs, 0o700);
        let _ = dirs.create(namespace.root_path());
        // One another user made would let that user change what iceoryx2 reads there.
        #[cfg(unix)]
        if let Ok(m) = std::fs::metadata(namespace.root_path()) {
            use std::os::unix::fs::MetadataExt;
            // SAFETY: geteuid has no preconditions and cannot fail.
            let me = unsafe { libc::geteuid() };
            if m.uid() != me {
                return Err(ClientError::Ipc(format!(
                    "the runtime directory {} of namespace {:?} belongs to user {}, not to this \
                     user ({me}): another user could change what iceoryx2 reads there; remove it \
                     or set POE_CALIB_RUNTIME_DIR to a directory of your own",
                    namespace.root_path().display(),
                    namespace.name(),
                    m.uid()
                )));
            }
        }
        // A damaged or foreign iceoryx2 segment is named, not trusted (nor waited on for ever).
        namespace
            .check_segments(Duration::from_millis(500))
            .map_err(ClientError::Ipc)?;
        // A library must not take over the host process's signals.
        let node = NodeBuilder::new()
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| {
                ClientError::Ipc(format!(
                    "node: {e:?}; if a segment of namespace {:?} in /dev/shm was damaged, stop \
                     its processes and remove its files (/dev/shm/{}*)",
                    namespace.name(),
                    namespace.prefix()
                ))
            })?;
        namespace.close_segments();
        let id: u64 = rand::random::<u64>() | 1;
        let name = |s: &str| services::name(s).map_err(ClientError::Ipc);
        let control_name = name(wire::CONTROL_SERVICE)?;
        let control_svc = services::open_control(&node, &control_name).map_err(ClientError::Ipc)?;
        let wake_svc = services::open_wake(&node, &control_name).map_err(ClientError::Ipc)?;
        let batch_name = name(&wire::batch_service(id))?;
        let reply_name = name(&wire::reply_service(id))?;
        let request_name = name(&wire::request_service(id))?;
        let request_svc =
            services::open_request_service(&node, &request_name, services::Opener::Client)
                .map_err(ClientError::Ipc)?;
        let batch_svc = services::open_batch_service(&node, &batch_name, services::Opener::Client)
            .map_err(ClientError::Ipc)?;
        let reply_svc = services::open_reply_service(&node, &reply_name, services::Opener::Client)
            .map_err(ClientError::Ipc)?;
        let reply_ev = services::open_reply_event(&node, &reply_name, services::Opener::Client)
            .map_err(ClientError::Ipc)?;
        let listener = reply_ev
            .listener_builder()
            .create()
            .map_err(ipc_err("reply listener"))?;
        let replies = reply_svc
            .subscriber_builder()
            .buffer_size(wire::REPLY_BUFFER)
            .create()
            .map_err(ipc_err("reply subscriber"))?;
        let control = control_svc
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc_err("control publisher"))?;
        let requests = request_svc
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc_err("request publisher"))?;
        let wake = wake_svc
            .notifier_builder()
            .create()
            .map_err(ipc_err("wake notifier"))?;
        let batch = batch_svc
            .publisher_builder()
            .initial_max_slice_len(64)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc_err("batch publisher"))?;
        let client = Client {
            inner: RefCell::new(Inner {
                node,
                id,
                opts,
                control,
                requests,
                wake,
                batch,
                replies,
                listener,
                _services: (
                    control_svc,
                    wake_svc,
                    batch_svc,
                    reply_svc,
                    reply_ev,
                    request_svc,
                ),
                next_request: 1,
                next_sequence: 1,
                last_hello: Instant::now(),
                // Through a link (one runs here, the daemon does not), a reply's notification
                // can come before the reply.
                waiter: Waiter::new(namespace.link_running() && namespace.daemon_pid().is_none()),
                unacked: BTreeMap::new(),
                resolved: HashMap::new(),
                answers: HashMap::new(),
                waiting: Default::default(),
                daemon_key: PublicKey::default(),
                session: SessionId::default(),
                mac_keys: HashMap::new(),
            }),
        };
        match client.call(
            Request::Hello {
                pid: std::process::id(),
            },
            "the daemon's welcome",
            |_| {},
        )? {
            Reply::Welcome { .. } => Ok(client),
            other => Err(unexpected("Welcome", other)),
        }
    }

    /// This client's id (it names the client's services).
    pub fn id(&self) -> u64 {
        self.inner.borrow().id
    }

    /// Registers a robot with its nominal model under a fresh random [`Credential`]
    /// ([`Robot::credential`]): keep it to change the robot from another process later.
    pub fn register_robot(&self, name: &str, nominal: &PoeModel) -> Result<Robot<'_>, ClientError> {
        self.register_robot_with(name, nominal, Credential::random())
    }

    /// Registers a robot under a credential of the caller's choice. Idempotent: registering
    /// again with the same model and credential succeeds; another credential is refused
    /// ([`ErrorCode::Unauthorized`]), another model too ([`ErrorCode::InvalidModel`]).
    pub fn register_robot_with(
        &self,
        name: &str,
        nominal: &PoeModel,
        credential: Credential,
    ) -> Result<Robot<'_>, ClientError> {
        wire::check_robot_name(name).map_err(ClientError::Invalid)?;
        nominal
            .validate()
            .map_err(|e| ClientError::Invalid(format!("model: {e}")))?;
        if credential.is_none() {
            return Err(ClientError::Invalid(
                "the credential must not be all zeros".into(),
            ));
        }
        let req = Request::Register {
            robot: name.to_string(),
            model: model_to_json(nominal),
            verifier: credential.verifier(),
        };
        self.expect_done(req)?;
        Ok(Robot {
            client: self,
            name: name.to_string(),
            n_joints: nominal.dof(),
            credential,
            repeat: false,
            check: false,
        })
    }

    /// A handle on an already registered robot (its nominal model is fetched), without a
    /// credential: add it with [`Robot::with_credential`] to change the robot.
    pub fn robot(&self, name: &str) -> Result<Robot<'_>, ClientError> {
        let mut r = Robot {
            client: self,
            name: name.to_string(),
            n_joints: 0,
            credential: Credential::NONE,
            repeat: false,
            check: false,
        };
        let (_, nominal) = r.model(Some(0))?;
        r.n_joints = nominal.dof();
        Ok(r)
    }

    /// A handle on a robot without asking the daemon for its model: for relays that know the
    /// joint count. The daemon still checks every batch's joint count against the robot's.
    pub fn robot_with_joints(&self, name: &str, n_joints: usize) -> Robot<'_> {
        Robot {
            client: self,
            name: name.to_string(),
            n_joints,
            credential: Credential::NONE,
            repeat: false,
            check: false,
        }
    }

    /// The daemon's status.
    pub fn status(&self) -> Result<Status, ClientError> {
        match self.call(Request::Status, "status", |_| {})? {
            Reply::Status(s) => Ok(s),
            other => Err(unexpected("Status", other)),
        }
    }

    /// Waits until every pushed batch is acknowledged; returns the first rejection, if any.
    pub fn flush(&self) -> Result<(), ClientError> {
        let deadline = Instant::now() + self.inner.borrow().opts.timeout;
        loop {
            self.pump()?;
            let mut inner = self.inner.borrow_mut();
            let mut first_err = None;
            let seqs: Vec<u64> = inner.resolved.keys().copied().collect();
            for s in seqs {
                if let Some(Err(e)) = inner.resolved.remove(&s) {
                    first_err.get_or_insert(e);
                }
            }
            if let Some(e) = first_err {
                return Err(e);
            }
            if inner.unacked.is_empty() {
                return Ok(());
            }
            let timeout = inner.opts.timeout;
            drop(inner);
            if Instant::now() >= deadline {
                return Err(ClientError::Timeout(timeout, "batch acknowledgements"));
            }
            self.wait_a_little(deadline);
        }
    }

    /// Reads every reply that arrived and returns the batches resolved since the last call
    /// (acknowledged or rejected), without blocking. It takes all of them, so do not mix it
    /// with [`Robot::push`] (which waits for its own) on one client.
    #[allow(clippy::type_complexity)]
    pub fn poll(&self) -> Result<Vec<(u64, Result<BatchAck, ClientError>)>, ClientError> {
        self.pump()?;
        Ok(self.inner.borrow_mut().resolved.drain().collect())
    }

    /// Blocks until a reply arrives or `max` passes (at most 50 ms per call).
    pub fn wait(&self, max: Duration) {
        self.wait_a_little(Instant::now() + max);
    }

    /// Batches sent and not yet acknowledged or rejected.
    pub fn in_flight(&self) -> usize {
        self.inner.borrow().unacked.len()
    }

    /// Test hook, not for robot software: the sequence number this client's next batch gets.
    /// Setting one it has sent makes the next push a retransmission of that batch (the daemon
    /// answers it as a duplicate and stores nothing again); tests use it to send the same
    /// (client, sequence) twice on purpose.
    #[doc(hidden)]
    pub fn set_next_sequence(&self, sequence: u64) {
        self.inner.borrow_mut().next_sequence = sequence;
    }

    fn expect_done(&self, req: Request) -> Result<(), ClientError> {
        self.expect_done_signed(req, Credential::NONE)
    }

    /// [`Client::expect_done`] for a change request, tagged with a key of `credential`.
    fn expect_done_signed(&self, req: Request, credential: Credential) -> Result<(), ClientError> {
        let timeout = self.inner.borrow().opts.timeout;
        match self.call_signed(req, credential, "the daemon's answer", timeout, |_| {})? {
            Reply::Done => Ok(()),
            other => Err(unexpected("Done", other)),
        }
    }

    /// Sends a request and waits for its final answer, passing progress to `progress`.
    fn call(
        &self,
        body: Request,
        what: &'static str,
        progress: impl FnMut(SolveProgress),
    ) -> Result<Reply, ClientError> {
        let timeout = self.inner.borrow().opts.timeout;
        self.call_within(body, what, timeout, progress)
    }

    /// [`Client::call`] with its own timeout.
    fn call_within(
        &self,
        body: Request,
        what: &'static str,
        timeout: Duration,
        progress: impl FnMut(SolveProgress),
    ) -> Result<Reply, ClientError> {
        self.call_signed(body, Credential::NONE, what, timeout, progress)
    }

    /// [`Client::call_within`] for a change request, tagged with a key of `credential` (none
    /// for [`Credential::NONE`]: the daemon then says the change needs the credential).
    fn call_signed(
        &self,
        body: Request,
        credential: Credential,
        what: &'static str,
        timeout: Duration,
        mut progress: impl FnMut(SolveProgress),
    ) -> Result<Reply, ClientError> {
        // While it waits for the answer, the thread asks for a short slice: its wake-up then
        // preempts bulk work on a busy machine (see `poe_calib_proto::sched`).
        let _slice = poe_calib_proto::sched::ShortSlice::new();
        let request = {
            let mut inner = self.inner.borrow_mut();
            let r = inner.next_request;
            inner.next_request += 1;
            inner.waiting.insert(r);
            r
        };
        let result = self.wait_for(request, body, credential, what, timeout, &mut progress);
        let mut inner = self.inner.borrow_mut();
        inner.waiting.remove(&request);
        inner.answers.remove(&request);
        result
    }

    #[allow(clippy::too_many_arguments)]
    fn wait_for(
        &self,
        request: u64,
        body: Request,
        credential: Credential,
        what: &'static str,
        timeout: Duration,
        progress: &mut impl FnMut(SolveProgress),
    ) -> Result<Reply, ClientError> {
        // The envelope as sent now: a change is tagged for the session of this moment, which
        // it remembers in `signed`.
        let signed = std::cell::Cell::new(None);
        let env = |inner: &mut Inner| {
            let mut e = Envelope {
                version: PROTOCOL_VERSION,
                client: inner.id,
                request,
                body: body.clone(),
            };
            if e.body.tag().is_some() {
                let session = inner.session;
                if let Some(key) = inner.mac_key(&credential) {
                    e.sign(&key, &session);
                }
                signed.set(Some(session));
            }
            e
        };
        let retry = self
            .inner
            .borrow()
            .opts
            .retransmit_after
            .max(Duration::from_millis(100))
            * 5;
        // A `Hello` is said again soon and then less often: through a link, the first one or
        // its `Welcome` can be lost while the links are still connecting the client's own
        // services (each side must learn of the other's subscription before it forwards), and
        // saying it again costs the daemon nothing but another `Welcome`.
        let hello = matches!(body, Request::Hello { .. });
        let mut resend_after = if hello { HELLO_RESEND } else { retry };
        let deadline = Instant::now() + timeout;
        let mut delivered = {
            let mut inner = self.inner.borrow_mut();
            let e = env(&mut inner);
            inner.send_control(&e)?
        };
        let mut last_heard = Instant::now();
        loop {
            self.pump()?;
            let answer = self
                .inner
                .borrow_mut()
                .answers
                .get_mut(&request)
                .and_then(|q| q.pop_front());
            match answer {
                Some(Reply::Progress { iteration, cost }) => {
                    last_heard = Instant::now();
                    progress(SolveProgress::Iteration { iteration, cost });
                    continue;
                }
                Some(Reply::Queued { ahead }) => {
                    last_heard = Instant::now();
                    progress(SolveProgress::Queued { ahead });
                    continue;
                }
                Some(Reply::Error { code, message }) => {
                    let mut inner = self.inner.borrow_mut();
                    // Tagged for a session the daemon no longer has (it restarted, and its
                    // Welcome came meanwhile): sent again, tagged for the new one.
                    if code == ErrorCode::Unauthorized
                        && signed.get().is_some_and(|s| s != inner.session)
                    {
                        let e = env(&mut inner);
                        delivered = inner.send_control(&e)?;
                        last_heard = Instant::now();
                        continue;
                    }
                    inner.answers.remove(&request);
                    return Err(ClientError::Daemon { code, message });
                }
                Some(other) => {
                    self.inner.borrow_mut().answers.remove(&request);
                    return Ok(other);
                }
                None => {}
            }
            if Instant::now() >= deadline {
                self.inner.borrow_mut().answers.remove(&request);
                return Err(ClientError::Timeout(timeout, what));
            }
            // Not delivered (no daemon, or its queue was full), or silence for long: the daemon
            // may have restarted. Say hello again and resend.
            if delivered == 0 || last_heard.elapsed() > resend_after {
                let mut inner = self.inner.borrow_mut();
                if !hello {
                    inner.hello()?;
                }
                let e = env(&mut inner);
                delivered = inner.send_control(&e)?;
                last_heard = Instant::now();
                resend_after = (resend_after * 2).min(retry);
            }
            self.wait_a_little(deadline);
        }
    }

    fn wait_a_little(&self, deadline: Instant) {
        let inner = &mut *self.inner.borrow_mut();
        let left = deadline.saturating_duration_since(Instant::now());
        inner
            .waiter
            .idle(&inner.listener, left.min(Duration::from_millis(50)));
    }

    /// Takes every reply that arrived, files acknowledgements and answers, and retransmits
    /// batches that waited too long.
    fn pump(&self) -> Result<(), ClientError> {
        let mut inner = self.inner.borrow_mut();
        let mut notified = false;
        let _ = inner.listener.try_wait(|_| notified = true);
        if notified {
            inner.waiter.woken();
        }
        loop {
            let env: ReplyEnvelope = match inner.replies.receive() {
                Ok(Some(s)) => match codec::decode(s.payload()) {
                    Ok(e) => e,
                    Err(e) => {
                        tracing::warn!(error = %e, "undecodable reply dropped");
                        continue;
                    }
                },
                Ok(None) => break,
                Err(e) => return Err(ClientError::Ipc(format!("reply receive: {e:?}"))),
            };
            match env.body {
                Reply::BatchAck {
                    sequence,
                    stored,
                    total,
                    duplicate,
                } => {
                    if inner.unacked.remove(&sequence).is_some() {
                        inner.resolved.insert(
                            sequence,
                            Ok(BatchAck {
                                sequence,
                                stored,
                                total,
                                duplicate,
                            }),
                        );
                    }
                }
                Reply::BatchRejected {
                    sequence,
                    code,
                    message,
                } => {
                    // Refused as unauthentic under an older session (the daemon restarted and
                    // its Welcome came before this): sent again, tagged for the new session.
                    let session = inner.session;
                    if code == ErrorCode::Unauthorized {
                        if let Some(p) = inner.unacked.get_mut(&sequence) {
                            if p.signed.is_some_and(|s| s != session) {
                                p.sent_at = None;
                                continue;
                            }
                        }
                    }
                    if inner.unacked.remove(&sequence).is_some() {
                        inner.resolved.insert(
                            sequence,
                            Err(ClientError::Rejected {
                                sequence,
                                code,
                                message,
                            }),
                        );
                    }
                }
                body => {
                    // Every Welcome (a connect's, or a restarted daemon's answer to a
                    // re-attaching Hello) carries the key and session that tags bind.
                    if let Reply::Welcome { key, session, .. } = &body {
                        if *key != inner.daemon_key {
                            inner.mac_keys.clear();
                        }
                        (inner.daemon_key, inner.session) = (*key, *session);
                    }
                    if inner.waiting.contains(&env.request) {
                        inner
                            .answers
                            .entry(env.request)
                            .or_default()
                            .push_back(body)
                    }
                }
            }
        }
        // Retransmit what waited too long, after a Hello (the daemon may be new).
        let due: Vec<u64> = inner
            .unacked
            .iter()
            .filter(|(_, p)| {
                p.sent_at
                    .is_none_or(|t| t.elapsed() >= inner.opts.retransmit_after)
            })
            .map(|(&s, _)| s)
            .collect();
        if !due.is_empty() {
            // An unanswered or undeliverable batch may mean a new daemon that does not know
            // this client yet: say hello first, at most once per retransmission interval (more
            // would only crowd the queues).
            if inner.last_hello.elapsed() >= inner.opts.retransmit_after {
                inner.hello()?;
                inner.last_hello = Instant::now();
            }
            // In sequence order, stopping at the first that is not delivered: the daemon must
            // never see a batch before an earlier one that it has not stored.
            for s in due {
                let sent = inner.send_batch(s)?;
                let p = inner.unacked.get_mut(&s).expect("due batch is pending");
                if sent == 0 {
                    p.sent_at = None;
                    break;
                }
                p.sent_at = Some(Instant::now());
            }
        }
        Ok(())
    }
}

impl Inner {
    /// The MAC key of `credential` for the daemon of the latest `Welcome` (`None` for
    /// [`Credential::NONE`]).
    fn mac_key(&mut self, credential: &Credential) -> Option<MacKey> {
        let daemon = self.daemon_key;
        self.mac_keys
            .entry(credential.0)
            .or_insert_with(|| credential.mac_key(&daemon))
            .clone()
    }

    /// Sends a request: `Hello` on the shared control service, any other on this client's own
    /// request service. Returns the number of receivers (0: not delivered).
    fn send_control(&self, env: &Envelope) -> Result<usize, ClientError> {
        let bytes = codec::encode(env).map_err(ClientError::Invalid)?;
        let port = match env.body {
            Request::Hello { .. } => &self.control,
            _ => &self.requests,
        };
        let n = port
            .loan_slice_uninit(bytes.len())
            .map_err(ipc_err("control loan"))?
            .write_from_slice(&bytes)
            .send()
            .map_err(ipc_err("control send"))?;
        let _ = self
            .wake
            .notify_with_custom_event_id(EventId::new(wire::WAKE_REQUEST));
        Ok(n)
    }

    fn hello(&self) -> Result<usize, ClientError> {
        self.send_control(&Envelope {
            version: PROTOCOL_VERSION,
            client: self.id,
            request: 0,
            body: Request::Hello {
                pid: std::process::id(),
            },
        })
    }

    /// Writes pending batch `seq` straight into a loaned shared-memory slice and sends it;
    /// returns the number of receivers (0: not delivered, retransmitted later).
    fn send_batch(&mut self, seq: u64) -> Result<usize, ClientError> {
        let credential = self.unacked[&seq].credential;
        let key = self.mac_key(&credential);
        let (session, client) = (self.session, self.id);
        let p = self.unacked.get_mut(&seq).expect("a pending batch");
        let loan = self
            .batch
            .loan_slice_uninit(p.samples.len())
            .map_err(ipc_err("batch loan"))?;
        let mut header = BatchHeader::new(&p.robot, p.n_joints, seq, p.samples.len());
        if p.repeat {
            header.flags |= poe_calib_proto::wire::FLAG_REPEAT;
        }
        if p.check {
            header.flags |= poe_calib_proto::wire::FLAG_CHECK;
        }
        let mut records = loan.write_from_fn(|i| SampleRecord::from_sample(&p.samples[i]));
        // The tag covers the records as they are in shared memory, so they are written first.
        if let Some(key) = key {
            header.sign(&key, &session, client, records.payload());
        }
        *records.user_header_mut() = header;
        p.signed = Some(session);
        let n = records.send().map_err(ipc_err("batch send"))?;
        let _ = self.wake.notify();
        Ok(n)
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        let inner = self.inner.borrow();
        let _ = inner.send_control(&Envelope {
            version: PROTOCOL_VERSION,
            client: inner.id,
            request: 0,
            body: Request::Goodbye,
        });
        let _ = &inner.node;
    }
}

impl Robot<'_> {
    /// The robot's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The robot's credential ([`Credential::NONE`] if this handle has none).
    pub fn credential(&self) -> Credential {
        self.credential
    }

    /// This handle with the robot's credential, so that it may push, calibrate, roll back and
    /// remove.
    pub fn with_credential(mut self, credential: Credential) -> Self {
        self.credential = credential;
        self
    }

    /// This handle storing what it pushes even where the robot holds the same samples already
    /// (real repeated measurements). By default a batch whose samples the daemon holds, whoever
    /// pushed them, is acknowledged as a duplicate and not stored again, so that a retried push
    /// stores nothing twice.
    pub fn with_repeats(mut self, repeat: bool) -> Self {
        self.repeat = repeat;
        self
    }

    /// Pushes check measurements: scored against the robot's current model, added to its
    /// accuracy record and health, never fitted. Returns once every batch is acknowledged
    /// durable, as [`Robot::push`] does; the robot's `status` then shows the check's score.
    pub fn push_checks(&self, samples: &[Sample]) -> Result<Vec<BatchAck>, ClientError> {
        let checks = Robot {
            client: self.client,
            name: self.name.clone(),
            n_joints: self.n_joints,
            credential: self.credential,
            repeat: self.repeat,
            check: true,
        };
        checks.push(samples)
    }

    /// Changes the robot's drift-watch policy: the `Some` fields of `policy`.
    pub fn set_policy(&self, policy: &wire::Policy) -> Result<(), ClientError> {
        self.client.expect_done_signed(
            Request::SetPolicy {
                robot: self.name.clone(),
                policy: policy.clone(),
                tag: [0; 16],
            },
            self.credential,
        )
    }

    /// Forgets the robot's fitting samples (durably); its versions, checks and accuracy record
    /// stay.
    pub fn clear_samples(&self) -> Result<(), ClientError> {
        self.client.expect_done_signed(
            Request::ClearSamples {
                robot: self.name.clone(),
                tag: [0; 16],
            },
            self.credential,
        )
    }

    /// The robot's accuracy record: every check batch's score, oldest first.
    pub fn accuracy(&self) -> Result<Vec<wire::AccuracyPoint>, ClientError> {
        let req = Request::Accuracy {
            robot: self.name.clone(),
        };
        match self.client.call(req, "the accuracy record", |_| {})? {
            Reply::Accuracy { points } => Ok(points),
            other => Err(unexpected("Accuracy", other)),
        }
    }

    /// The robot's joint count (of its nominal model).
    pub fn n_joints(&self) -> usize {
        self.n_joints
    }

    /// Pushes samples and returns once every one is acknowledged durable (batches of at most
    /// [`wire::MAX_BATCH_SAMPLES`]). A rejected batch stores nothing and fails the call.
    pub fn push(&self, samples: &[Sample]) -> Result<Vec<BatchAck>, ClientError> {
        let seqs = self.push_pipelined(samples)?;
        let deadline = Instant::now() + self.client.inner.borrow().opts.timeout;
        let mut acks = Vec::with_capacity(seqs.len());
        for s in seqs {
            loop {
                self.client.pump()?;
                let r = self.client.inner.borrow_mut().resolved.remove(&s);
                match r {
                    Some(Ok(a)) => {
                        acks.push(a);
                        break;
                    }
                    Some(Err(e)) => return Err(e),
                    None => {}
                }
                if Instant::now() >= deadline {
                    let t = self.client.inner.borrow().opts.timeout;
                    return Err(ClientError::Timeout(t, "batch acknowledgements"));
                }
                self.client.wait_a_little(deadline);
            }
        }
        Ok(acks)
    }

    /// Sends samples without waiting (at most [`wire::BATCH_BUFFER`] batches in flight; beyond
    /// that it waits for acknowledgements); [`Client::flush`] waits for them. Returns the batches'
    /// sequence numbers.
    pub fn push_pipelined(&self, samples: &[Sample]) -> Result<Vec<u64>, ClientError> {
        if samples.is_empty() {
            return Ok(Vec::new());
        }
        let mut seqs = Vec::new();
        for chunk in samples.chunks(wire::MAX_BATCH_SAMPLES) {
            // Bound what is in flight.
            let deadline = Instant::now() + self.client.inner.borrow().opts.timeout;
            while self.client.inner.borrow().unacked.len() >= wire::BATCH_BUFFER {
                self.client.pump()?;
                if Instant::now() >= deadline {
                    let t = self.client.inner.borrow().opts.timeout;
                    return Err(ClientError::Timeout(t, "room in the batch queue"));
                }
                self.client.wait_a_little(deadline);
            }
            let mut inner = self.client.inner.borrow_mut();
            let seq = inner.next_sequence;
            inner.next_sequence += 1;
            // Batches reach the daemon in sequence order: while an earlier one is undelivered,
            // this one waits for the retransmission that delivers them in order.
            let blocked = inner.unacked.values().any(|p| p.sent_at.is_none());
            inner.unacked.insert(
                seq,
                PendingBatch {
                    robot: self.name.clone(),
                    credential: self.credential,
                    signed: None,
                    repeat: self.repeat,
                    check: self.check,
                    n_joints: self.n_joints,
                    samples: chunk.to_vec(),
                    sent_at: None,
                },
            );
            if !blocked && inner.send_batch(seq)? > 0 {
                inner.unacked.get_mut(&seq).expect("just inserted").sent_at = Some(Instant::now());
            }
            seqs.push(seq);
        }
        Ok(seqs)
    }

    /// Calibrates from every stored sample; `progress(iteration, cost)` is called as the solver
    /// goes. Waits up to the client's timeout.
    pub fn calibrate(
        &self,
        options: &CalibrateOptions,
        progress: impl FnMut(u32, f64),
    ) -> Result<Calibrated, ClientError> {
        let timeout = self.client.inner.borrow().opts.timeout;
        self.calibrate_within(options, timeout, progress)
    }

    /// [`Robot::calibrate`], waiting at most `timeout` for the result
    /// ([`ClientError::Timeout`] after it; the daemon still finishes and stores the solve).
    pub fn calibrate_within(
        &self,
        options: &CalibrateOptions,
        timeout: Duration,
        mut progress: impl FnMut(u32, f64),
    ) -> Result<Calibrated, ClientError> {
        self.calibrate_watching(options, timeout, |p| {
            if let SolveProgress::Iteration { iteration, cost } = p {
                progress(iteration, cost)
            }
        })
    }

    /// [`Robot::calibrate_within`], telling `progress` also when the calibration waits for a
    /// solver thread and how many start before it ([`SolveProgress::Queued`]).
    pub fn calibrate_watching(
        &self,
        options: &CalibrateOptions,
        timeout: Duration,
        progress: impl FnMut(SolveProgress),
    ) -> Result<Calibrated, ClientError> {
        let req = Request::Calibrate {
            robot: self.name.clone(),
            options: options.clone(),
            tag: [0; 16],
        };
        match self
            .client
            .call_signed(req, self.credential, "the calibration", timeout, progress)?
        {
            Reply::Calibrated {
                version,
                model,
                report,
            } => Ok(Calibrated {
                version,
                model: parse_model(&model, "daemon reply")
                    .map_err(|e| ClientError::Protocol(e.to_string()))?,
                report: serde_json::from_str(&report)
                    .map_err(|e| ClientError::Protocol(format!("report: {e}")))?,
            }),
            other => Err(unexpected("Calibrated", other)),
        }
    }

    /// A model version (`None`: the current one; 0: the nominal) and its number.
    pub fn model(&self, version: Option<u32>) -> Result<(u32, PoeModel), ClientError> {
        let req = Request::GetModel {
            robot: self.name.clone(),
            version,
        };
        match self.client.call(req, "the model", |_| {})? {
            Reply::Model { version, model } => Ok((
                version,
                parse_model(&model, "daemon reply")
                    .map_err(|e| ClientError::Protocol(e.to_string()))?,
            )),
            other => Err(unexpected("Model", other)),
        }
    }

    /// The robot's model versions, oldest first.
    pub fn history(&self) -> Result<Vec<VersionInfo>, ClientError> {
        let req = Request::History {
            robot: self.name.clone(),
        };
        match self.client.call(req, "the history", |_| {})? {
            Reply::History { versions } => Ok(versions),
            other => Err(unexpected("History", other)),
        }
    }

    /// Makes an earlier version current.
    pub fn rollback(&self, version: u32) -> Result<(), ClientError> {
        self.client.expect_done_signed(
            Request::Rollback {
                robot: self.name.clone(),
                version,
                tag: [0; 16],
            },
            self.credential,
        )
    }

    /// This robot's entry in the daemon's status.
    pub fn status(&self) -> Result<wire::RobotStatus, ClientError> {
        self.client
            .status()?
            .robots
            .into_iter()
            .find(|r| r.name == self.name)
            .ok_or_else(|| ClientError::Daemon {
                code: ErrorCode::UnknownRobot,
                message: format!("no robot named {:?} is registered", self.name),
            })
    }

    /// Removes the robot, its models and samples from the daemon.
    pub fn remove(self) -> Result<(), ClientError> {
        self.client.expect_done_signed(
            Request::Remove {
                robot: self.name.clone(),
                tag: [0; 16],
            },
            self.credential,
        )
    }
}

/// The error for a reply of the wrong kind: a daemon speaking another protocol.
fn unexpected(expected: &str, got: Reply) -> ClientError {
    ClientError::Protocol(format!("expected {expected}, got {got:?}"))
}
