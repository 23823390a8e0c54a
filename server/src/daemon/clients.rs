//! Clients and their limits: each client's ports (request, batch and reply services, its reply
//! event), the request-rate limiter and the warning throttle, the `Hello` that opens a client's
//! services, the check that a sample comes from the node that said `Hello`, and the sweep that
//! drops clients whose process is gone.
//!
//! May call: the transport (iceoryx2 services of `poe_calib_proto::services`) and the loop's
//! reply path ([`super::requests`]). Never blocks: every receive is non-blocking and every send
//! overflows safely.

use super::*;

/// At most one log line a second for a kind of bad input, each saying how many it stands for:
/// a flood of garbage writes a line a second, not a line a message.
#[derive(Debug, Default)]
pub(super) struct Throttle {
    pub(super) last: Option<Instant>,
    pub(super) suppressed: u64,
}

impl Throttle {
    /// `Some(n)` when a line may be written now, `n` the events suppressed since the last one.
    pub(super) fn admit(&mut self, now: Instant) -> Option<u64> {
        match self.last {
            Some(t) if now.duration_since(t) < Duration::from_secs(1) => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last = Some(now);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

pub(super) struct ClientPorts {
    pub(super) pid: u32,
    /// The control publisher its `Hello` came from: only that port may act for this client id
    /// (client ids are visible in service names; publisher ids are iceoryx2's, not forgeable
    /// through its API). Behind a Zenoh link it is the link's port.
    pub(super) sender: iceoryx2::identifiers::UniquePublisherId,
    /// The iceoryx2 node of `sender`: requests on the client's own request service are acted
    /// on only from a publisher of this node (`None`: not found, and none is).
    pub(super) node: Option<iceoryx2::identifiers::UniqueNodeId>,
    /// The publisher on the request service found to be of `node` (looked up once).
    pub(super) request_port: Option<iceoryx2::identifiers::UniquePublisherId>,
    /// Likewise on the batch service.
    pub(super) batch_port: Option<iceoryx2::identifiers::UniquePublisherId>,
    pub(super) batch: Subscriber<ipc::Service, [SampleRecord], BatchHeader>,
    pub(super) batch_svc: BatchService,
    pub(super) requests: Subscriber<ipc::Service, [u8], ()>,
    pub(super) request_svc: BytesService,
    pub(super) reply: Publisher<ipc::Service, [u8], ()>,
    pub(super) reply_notifier: Notifier<ipc::Service>,
    pub(super) limiter: RequestLimiter,
    /// The session nonce every tag of this client binds: fresh whenever the daemon takes a
    /// client id it does not know, so a tag recorded before (another daemon's, or this one's for
    /// a client that left) is worthless.
    pub(super) session: wire::SessionId,
    /// The highest request id of an authentic change of this session: a change must come with
    /// a higher one, so a recorded change cannot be sent again even through the link's port.
    pub(super) last_change: u64,
    /// Whether an authentic change or batch came in this session: until one does, a refused
    /// one may be a client that missed this session's `Welcome` ([`Daemon::rewelcome`]).
    pub(super) authentic: bool,
    /// When the daemon last sent this client its `Welcome` again.
    pub(super) rewelcomed: Option<Instant>,
}

/// Control requests a client may send: a token bucket of `burst` refilled at `rate` a second
/// ([`DaemonConfig::max_requests_per_s`], bursts of a tenth of it; by default 50,000 a second,
/// while a status round trip takes about 20 us, so a client that waits for its answers stays far
/// below). Past it requests are dropped, and the client is told so (with `Limit`, at most once a
/// second), so that a flooding client costs the daemon little and learns why it gets no answers.
pub(super) struct RequestLimiter {
    pub(super) rate: f64,
    pub(super) burst: f64,
    pub(super) tokens: f64,
    pub(super) at: Instant,
    pub(super) warned: Option<Instant>,
    pub(super) dropped: u64,
}

impl RequestLimiter {
    pub(super) fn new(rate: f64) -> Self {
        let burst = (rate / 10.0).max(1.0);
        RequestLimiter {
            rate,
            burst,
            tokens: burst,
            at: Instant::now(),
            warned: None,
            dropped: 0,
        }
    }

    /// Takes a token; `false` if there is none.
    pub(super) fn take(&mut self, now: Instant) -> bool {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.at = now;
        self.tokens = (self.tokens + dt * self.rate).min(self.burst);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            self.dropped += 1;
            false
        }
    }

    /// Whether to tell the client (once a second at most).
    pub(super) fn should_warn(&mut self, now: Instant) -> bool {
        let due = self
            .warned
            .is_none_or(|w| now.duration_since(w) >= Duration::from_secs(1));
        if due {
            self.warned = Some(now);
        }
        due
    }
}

/// The callback a service's `dynamic_config().list_publishers` takes.
pub(super) type PublisherVisit<'a> = &'a mut dyn FnMut(&PublisherDetails) -> CallbackProgression;

/// The iceoryx2 node of `publisher`, found by `list` (a service's `list_publishers`, from its
/// dynamic configuration), if it is one of the service's publishers.
pub(super) fn node_in(
    list: impl FnOnce(PublisherVisit<'_>),
    publisher: iceoryx2::identifiers::UniquePublisherId,
) -> Option<iceoryx2::identifiers::UniqueNodeId> {
    let mut node = None;
    list(&mut |p| {
        if p.publisher_id == publisher {
            node = Some(p.node_id);
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    });
    node
}

/// Whether publisher `from` of a client's service is of the client's `node` (the one that said
/// `Hello`), found by `list` (the service's `list_publishers`) and remembered in `port`, the
/// service's publisher known to be the client's.
pub(super) fn of_hello_node(
    port: &mut Option<iceoryx2::identifiers::UniquePublisherId>,
    node: Option<iceoryx2::identifiers::UniqueNodeId>,
    from: iceoryx2::identifiers::UniquePublisherId,
    list: impl FnOnce(PublisherVisit<'_>),
) -> bool {
    if *port == Some(from) {
        return true;
    }
    let found = node_in(list, from);
    let same = found.is_some() && found == node;
    if same {
        *port = Some(from);
    }
    same
}

/// How long the daemon keeps trying to open the services of a client whose `Hello` came first.
/// Through a link the `Hello` crosses on the shared control service at once, while the client's
/// own services appear only after both links' discovery (tens of milliseconds); locally they
/// exist before the `Hello` is sent, and a client whose services never open is given up (with
/// a warning) after this long.
pub(super) const HELLO_PATIENCE: Duration = Duration::from_secs(2);

/// How often a waiting `Hello` is tried again (opening a client's services reads files).
pub(super) const HELLO_RETRY: Duration = Duration::from_millis(5);

/// Most `Hello`s waiting for their client's services (one per client id and per control
/// publisher, since a publisher speaks for one client; more are dropped, and the client says
/// `Hello` again).
pub(super) const MAX_PENDING_HELLOS: usize = 64;

/// A `Hello` whose client's services did not open yet.
#[derive(Debug)]
pub(super) struct PendingHello {
    client: u64,
    request: u64,
    pid: u32,
    sender: iceoryx2::identifiers::UniquePublisherId,
    since: Instant,
    tried: Instant,
}

impl Daemon {
    pub(super) fn hello(
        &mut self,
        client: u64,
        request: u64,
        pid: u32,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) {
        let fresh = !self.clients.contains_key(&client);
        if let Some(c) = self.clients.get_mut(&client) {
            c.pid = pid;
        } else {
            if self.clients.len() >= wire::MAX_CLIENTS {
                tracing::warn!(
                    client = %ClientId(client),
                    "client refused: at MAX_CLIENTS"
                );
                return;
            }
            if let Err(e) = self.connect_client(client, pid, sender) {
                tracing::debug!(client = %ClientId(client), error = %e, "client's services do not open yet");
                self.hello_later(client, request, pid, sender);
                return;
            }
        }
        // Request 0 is a client re-attaching before a retransmission: nobody waits for an
        // answer, and answering every one would only crowd the client's reply queue. But a
        // client this daemon did not know (it restarted) gets its new session that way: its
        // tags must bind it.
        if request != 0 || fresh {
            self.welcome(client, request);
        }
    }

    fn welcome(&mut self, client: u64, request: u64) {
        let session = self.clients[&client].session;
        self.reply(
            client,
            request,
            Reply::Welcome {
                pid: std::process::id(),
                key: self.keys.public(),
                session,
            },
        );
    }

    fn connect_client(
        &mut self,
        client: u64,
        pid: u32,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) -> Result<(), DaemonError> {
        let ports = self.open_client(client, pid, sender)?;
        self.clients.insert(client, ports);
        self.order.push_back(client);
        tracing::info!(client = %ClientId(client), pid, "client connected");
        Ok(())
    }

    /// Keeps a `Hello` whose client's services did not open, to try again (its latest request
    /// is the one answered).
    fn hello_later(
        &mut self,
        client: u64,
        request: u64,
        pid: u32,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) {
        if let Some(p) = self
            .pending_hellos
            .iter_mut()
            .find(|p| p.client == client || p.sender == sender)
        {
            // The latest Hello of this client, or of this publisher (which speaks for one client
            // only), replaces the one waiting; a re-attaching Hello (request 0) keeps the request
            // that waits for its Welcome.
            if request != 0 || p.client != client {
                p.request = request;
            }
            (p.client, p.pid, p.sender) = (client, pid, sender);
            return;
        }
        if self.pending_hellos.len() >= MAX_PENDING_HELLOS {
            tracing::warn!(client = %ClientId(client), "client's Hello dropped: too many clients connecting");
            return;
        }
        self.pending_hellos.push_back(PendingHello {
            client,
            request,
            pid,
            sender,
            since: Instant::now(),
            tried: Instant::now(),
        });
    }

    /// Tries the waiting `Hello`s again, each at most every [`HELLO_RETRY`]: a client whose services now open is welcomed, one that
    /// waited [`HELLO_PATIENCE`] is given up with a warning (it says `Hello` again later).
    /// Returns whether any are still waiting.
    pub(super) fn retry_hellos(&mut self) -> bool {
        for _ in 0..self.pending_hellos.len() {
            let Some(p) = self.pending_hellos.pop_front() else {
                break;
            };
            if self.clients.contains_key(&p.client) {
                continue;
            }
            if p.tried.elapsed() < HELLO_RETRY {
                self.pending_hellos.push_back(p);
                continue;
            }
            if self.clients.len() >= wire::MAX_CLIENTS {
                tracing::warn!(client = %ClientId(p.client), "client refused: at MAX_CLIENTS");
                continue;
            }
            let mut p = p;
            p.tried = Instant::now();
            match self.connect_client(p.client, p.pid, p.sender) {
                Ok(()) => {
                    tracing::debug!(client = %ClientId(p.client), waited_ms = p.since.elapsed().as_millis() as u64, "client's services opened after its Hello");
                    self.welcome(p.client, p.request);
                }
                Err(e) if p.since.elapsed() >= HELLO_PATIENCE => {
                    tracing::warn!(client = %ClientId(p.client), error = %e, "client's services do not open");
                }
                Err(_) => self.pending_hellos.push_back(p),
            }
        }
        !self.pending_hellos.is_empty()
    }

    pub(super) fn open_client(
        &self,
        client: u64,
        pid: u32,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) -> Result<ClientPorts, DaemonError> {
        let batch_name = services::name(&wire::batch_service(client))?;
        let reply_name = services::name(&wire::reply_service(client))?;
        let request_name = services::name(&wire::request_service(client))?;
        // A client subscribes to its replies before it says Hello; a mirror of a remote
        // client's services has the link's subscriber once the link's bridge is open. Until
        // then a Welcome would be lost: the Hello waits ([`Daemon::retry_hellos`]). Checked
        // first, as it creates no port.
        let reply_svc = open_reply_service(&self.node, &reply_name, services::Opener::Daemon)?;
        if reply_svc.dynamic_config().number_of_subscribers() == 0 {
            return Err(DaemonError::Ipc(
                "the client's reply service has no subscriber yet".into(),
            ));
        }
        let request_svc =
            open_request_service(&self.node, &request_name, services::Opener::Daemon)?;
        let requests = request_svc
            .subscriber_builder()
            .buffer_size(wire::REQUEST_BUFFER)
            .create()
            .map_err(ipc("request subscriber"))?;
        // The node of the port that said Hello, from the control service's publishers.
        let node = node_in(|f| self.control.dynamic_config().list_publishers(f), sender);
        let batch_svc = open_batch_service(&self.node, &batch_name, services::Opener::Daemon)?;
        let batch = batch_svc
            .subscriber_builder()
            .buffer_size(wire::BATCH_BUFFER)
            .create()
            .map_err(ipc("batch subscriber"))?;
        let reply = reply_svc
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            // Never wait on a client (or on a link carrying its replies to another host).
            .backpressure_strategy(iceoryx2::prelude::BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc("reply publisher"))?;
        let reply_ev = open_reply_event(&self.node, &reply_name, services::Opener::Daemon)?;
        let reply_notifier = reply_ev
            .notifier_builder()
            .create()
            .map_err(ipc("reply notifier"))?;
        Ok(ClientPorts {
            pid,
            sender,
            node,
            request_port: None,
            batch_port: None,
            batch,
            batch_svc,
            requests,
            request_svc,
            reply,
            reply_notifier,
            limiter: RequestLimiter::new(self.cfg.max_requests_per_s),
            session: wire::random_session(),
            last_change: 0,
            authentic: false,
            rewelcomed: None,
        })
    }

    /// Housekeeping: forget clients whose process is gone, and clean dead iceoryx2 nodes
    /// (on a [`Sweep::Full`], or when a client died).
    pub(super) fn sweep(&mut self, kind: Sweep) {
        let dead: Vec<u64> = self
            .clients
            .iter()
            .filter(|(_, c)| !std::path::Path::new(&format!("/proc/{}", c.pid)).exists())
            .map(|(&id, _)| id)
            .collect();
        for &id in &dead {
            tracing::info!(
                client = %ClientId(id),
                "client process is gone; dropping its ports"
            );
            self.clients.remove(&id);
            self.order.retain(|&c| c != id);
        }
        // Node cleanup reads every node's description in the namespace: do it when a client
        // died, and otherwise only on the slow period.
        if kind == Sweep::Quick && dead.is_empty() {
            return;
        }
        let c = self.node.try_cleanup_dead_nodes();
        if c.cleanups > 0 || c.failed_cleanups > 0 {
            tracing::info!(
                cleaned = c.cleanups,
                failed = c.failed_cleanups,
                "dead iceoryx2 nodes"
            );
        }
    }
}

/// How much housekeeping a sweep does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Sweep {
    /// Dead clients only.
    Quick,
    /// Dead clients and the namespace's dead iceoryx2 nodes (reads every node's description).
    Full,
}
