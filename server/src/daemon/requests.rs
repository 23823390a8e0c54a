//! Request handling: the control service (`Hello`), each client's request queue, and the
//! dispatch of one request (register, calibrate, model reads, history, rollback, remove,
//! status) with its authentication; the reply path every part of the daemon answers through.
//!
//! May call: the store (in memory), [`super::solver`] to start a solve, [`super::durability`] to
//! commit a change, [`super::clients`] to open a client's services.

use super::*;

/// Why a change to `robot` was refused, for the client.
pub(super) fn unauthorised_message(robot: &str, given: &wire::Tag) -> String {
    // A client without the credential sends a zero tag.
    if *given == [0; 16] {
        format!(
            "robot {robot:?}: this change needs the robot's credential (chosen at registration; \
             `poe-calib register` prints it); nothing was changed"
        )
    } else {
        format!("robot {robot:?}: wrong credential; nothing was changed")
    }
}

impl Daemon {
    /// Sends `body` to `client` and wakes it.
    pub(super) fn reply(&mut self, client: u64, request: u64, body: Reply) {
        if self.send_reply(client, request, body) {
            self.notify_client(client);
        }
    }

    /// Wakes `client` for the replies sent to it.
    pub(super) fn notify_client(&self, client: u64) {
        if let Some(c) = self.clients.get(&client) {
            let _ = c.reply_notifier.notify();
        }
    }

    /// Publishes `body` to `client` without waking it ([`Daemon::notify_client`] does); whether
    /// it was sent.
    pub(super) fn send_reply(&mut self, client: u64, request: u64, body: Reply) -> bool {
        let Some(c) = self.clients.get(&client) else {
            return false;
        };
        let msg = ReplyEnvelope {
            version: PROTOCOL_VERSION,
            request,
            body,
        };
        let bytes = match codec::encode(&msg) {
            Ok(b) => b,
            Err(e) => {
                // Too large for the protocol: the client gets an error instead of silence.
                tracing::error!(error = %e, "reply does not encode");
                let fallback = ReplyEnvelope {
                    version: PROTOCOL_VERSION,
                    request,
                    body: Reply::Error {
                        code: ErrorCode::Limit,
                        message: format!("the reply is too large for the protocol: {e}"),
                    },
                };
                match codec::encode(&fallback) {
                    Ok(b) => b,
                    Err(_) => return false,
                }
            }
        };
        let sent = c
            .reply
            .loan_slice_uninit(bytes.len())
            .map(|s| s.write_from_slice(&bytes))
            .map_err(|e| format!("{e:?}"))
            .and_then(|s| s.send().map_err(|e| format!("{e:?}")));
        match sent {
            Ok(_) => true,
            Err(e) => {
                tracing::warn!(client = %ClientId(client), error = %e, "reply not sent");
                false
            }
        }
    }

    pub(super) fn error(&mut self, client: u64, request: u64, code: ErrorCode, message: String) {
        tracing::debug!(?code, %message, "request failed");
        self.reply(client, request, Reply::Error { code, message });
    }

    pub(super) fn drain_control(&mut self, sub: &Subscriber<ipc::Service, [u8], ()>) -> bool {
        let mut any = false;
        // Bounded per pass so that a flood of control messages cannot starve batches.
        for _ in 0..256 {
            let sample = match sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "control receive failed");
                    break;
                }
            };
            any = true;
            let sender = sample.header().publisher_id();
            let env: Envelope = match codec::decode(sample.payload()) {
                Ok(e) => e,
                Err(e) => {
                    // No trustworthy sender to answer: log (throttled) and go on.
                    if let Some(more) = self.warn_undecodable.admit(Instant::now()) {
                        tracing::warn!(
                            error = %e,
                            bytes = sample.payload().len(),
                            suppressed_since_last = more,
                            "undecodable control message dropped"
                        );
                    }
                    continue;
                }
            };
            drop(sample);
            // The shared service carries only Hello (and, from an older client, anything, which
            // the version check answers); every other request comes on the client's own
            // request service.
            if env.version == PROTOCOL_VERSION && !matches!(env.body, Request::Hello { .. }) {
                if let Some(more) = self.warn_undecodable.admit(Instant::now()) {
                    tracing::warn!(
                        client = %ClientId(env.client),
                        suppressed_since_last = more,
                        "a request other than Hello on the shared control service dropped"
                    );
                }
                continue;
            }
            self.handle_request(env, sender);
        }
        any
    }

    /// One round-robin pass over the clients' own request services, at most
    /// `REQUEST_BUDGET` requests each: a flooding client fills only its own queue and gets only
    /// its share of a pass.
    pub(super) fn drain_requests(&mut self) -> bool {
        const REQUEST_BUDGET: usize = 32;
        let mut any = false;
        let ids: Vec<u64> = self.order.iter().copied().collect();
        for id in ids {
            for _ in 0..REQUEST_BUDGET {
                let Some(c) = self.clients.get_mut(&id) else {
                    break;
                };
                let sample = match c.requests.receive() {
                    Ok(Some(s)) => s,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(client = %ClientId(id), error = ?e, "request receive failed");
                        break;
                    }
                };
                any = true;
                let from = sample.header().publisher_id();
                let hello_port = c.sender;
                // Another process may open this service (its name holds the client id): only a
                // publisher of the node that said Hello speaks for the client.
                let theirs = of_hello_node(&mut c.request_port, c.node, from, |f| {
                    c.request_svc.dynamic_config().list_publishers(f)
                });
                let decoded = codec::decode::<Envelope>(sample.payload());
                drop(sample);
                let env = match decoded {
                    Ok(e)
                        if theirs && e.client == id && !matches!(e.body, Request::Hello { .. }) =>
                    {
                        e
                    }
                    Ok(_) if !theirs => {
                        if let Some(more) = self.warn_spoofed.admit(Instant::now()) {
                            tracing::warn!(
                                client = %ClientId(id),
                                suppressed_since_last = more,
                                "a request for a client from another process dropped"
                            );
                        }
                        continue;
                    }
                    Ok(_) => {
                        tracing::debug!(
                            client = %ClientId(id),
                            "a Hello, or another client's id, on a client's request service dropped"
                        );
                        continue;
                    }
                    Err(e) => {
                        if let Some(more) = self.warn_undecodable.admit(Instant::now()) {
                            tracing::warn!(
                                client = %ClientId(id),
                                error = %e,
                                suppressed_since_last = more,
                                "undecodable request dropped"
                            );
                        }
                        continue;
                    }
                };
                self.handle_request(env, hello_port);
            }
        }
        any
    }

    /// Handles one request: the gate ([`Self::admit`]), then the request's own handler, whose
    /// [`Outcome`] is answered here.
    pub(super) fn handle_request(
        &mut self,
        env: Envelope,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) {
        let (client, request) = (env.client, env.request);
        match self.admit(&env, sender) {
            Ok(()) => {}
            Err(Some(outcome)) => return self.answer(client, request, outcome),
            Err(None) => return,
        }
        // A change (calibrate, roll back, remove) must carry its tag; checked before anything
        // else about it, so a caller without the credential learns only whether the robot exists.
        if let Request::Calibrate { robot, .. }
        | Request::Rollback { robot, .. }
        | Request::Remove { robot, .. }
        | Request::SetPolicy { robot, .. }
        | Request::ClearSamples { robot, .. } = &env.body
        {
            if !self.authorised(client, request, robot, &env.body) {
                return;
            }
        }
        let outcome = match env.body {
            Request::Hello { pid } => {
                self.hello(client, request, pid, sender);
                Outcome::Later
            }
            Request::Goodbye => {
                self.clients.remove(&client);
                self.order.retain(|&c| c != client);
                tracing::info!(client = %ClientId(client), "client left");
                Outcome::Later
            }
            Request::Register {
                robot,
                model,
                verifier,
            } => self.register(robot, model, verifier),
            Request::Calibrate { robot, options, .. } => {
                self.calibrate(client, request, robot, options)
            }
            Request::GetModel { robot, version } => self.get_model(&robot, version),
            Request::History { robot } => match self.store.robots.get(&robot) {
                Some(r) => Outcome::Answer(Reply::History {
                    versions: r.history(),
                }),
                None => unknown_robot(&robot),
            },
            Request::Rollback { robot, version, .. } => {
                self.rollback(client, request, robot, version)
            }
            Request::Remove { robot, .. } => self.remove(&robot),
            Request::Status => Outcome::Answer(Reply::Status(self.status())),
            Request::SetPolicy { robot, policy, .. } => {
                self.set_policy(client, request, &robot, &policy)
            }
            Request::ClearSamples { robot, .. } => self.clear_samples(client, request, &robot),
            Request::Accuracy { robot } => self.accuracy(&robot),
        };
        self.answer(client, request, outcome);
    }

    /// The gate every request passes: the protocol version, a known client, the port that said
    /// `Hello`, the client's request rate, and not shutting down. `Err(None)`: dropped
    /// unanswered (an answer would go to the wrong process, or to nobody).
    fn admit(
        &mut self,
        env: &Envelope,
        sender: iceoryx2::identifiers::UniquePublisherId,
    ) -> Result<(), Option<Outcome>> {
        let client = env.client;
        if env.version != PROTOCOL_VERSION {
            return Err(Some(Outcome::Fail(
                ErrorCode::UnsupportedVersion,
                format!(
                    "protocol version {} is not supported (daemon speaks {PROTOCOL_VERSION})",
                    env.version
                ),
            )));
        }
        let hello = matches!(env.body, Request::Hello { .. });
        if !hello && !self.clients.contains_key(&client) {
            tracing::debug!(client = %ClientId(client), "request from an unknown client dropped");
            return Err(None);
        }
        // Only the port that said Hello acts for its client id: another process that writes the
        // id into an envelope (ids are in service names) is dropped, unanswered (an answer would
        // go to the real client).
        if self
            .clients
            .get(&client)
            .is_some_and(|c| c.sender != sender)
        {
            if let Some(more) = self.warn_spoofed.admit(Instant::now()) {
                tracing::warn!(
                    client = %ClientId(client),
                    suppressed_since_last = more,
                    "a request for a client from another process dropped"
                );
            }
            return Err(None);
        }
        if !hello {
            if let Some(c) = self.clients.get_mut(&client) {
                let now = Instant::now();
                if !c.limiter.take(now) {
                    if !c.limiter.should_warn(now) {
                        return Err(None);
                    }
                    let (dropped, rate, burst) =
                        (c.limiter.dropped, c.limiter.rate, c.limiter.burst);
                    tracing::warn!(
                        client = %ClientId(client),
                        dropped,
                        "client over its request rate; dropping"
                    );
                    return Err(Some(Outcome::Fail(
                        ErrorCode::Limit,
                        format!(
                            "too many requests: at most {rate} a second per client (bursts of {burst}); \
                             {dropped} dropped so far, this one among them"
                        ),
                    )));
                }
            }
        }
        if self.shutting_down {
            return Err(Some(Outcome::Fail(
                ErrorCode::ShuttingDown,
                "the daemon is shutting down".into(),
            )));
        }
        Ok(())
    }

    /// Answers `outcome` now, unless it comes later.
    pub(super) fn answer(&mut self, client: u64, request: u64, outcome: Outcome) {
        match outcome {
            Outcome::Answer(body) => self.reply(client, request, body),
            Outcome::Fail(code, message) => self.error(client, request, code, message),
            Outcome::Later => {}
        }
    }

    fn get_model(&self, robot: &str, version: Option<u32>) -> Outcome {
        let Some(r) = self.store.robots.get(robot) else {
            return unknown_robot(robot);
        };
        let v = version.unwrap_or(r.current);
        match r.version(v) {
            Some(sv) => Outcome::Answer(Reply::Model {
                version: v,
                model: sv.model.clone(),
            }),
            None => Outcome::Fail(
                ErrorCode::UnknownVersion,
                format!("robot {robot:?} has no version {v}"),
            ),
        }
    }

    /// Makes `version` current: it takes effect, and is answered, once durable.
    fn rollback(&mut self, client: u64, request: u64, robot: String, version: u32) -> Outcome {
        let Some(r) = self.store.robots.get_mut(&robot) else {
            return unknown_robot(&robot);
        };
        let incarnation = r.incarnation();
        let Some(rec) = r.prepare_rollback(version) else {
            return Outcome::Fail(
                ErrorCode::UnknownVersion,
                format!("robot {robot:?} has no version {version}"),
            );
        };
        let change = Change {
            robot,
            incarnation,
            record: Arc::new(rec),
            kind: ChangeKind::Current(version),
        };
        self.commit(
            Lane::Models,
            vec![change],
            vec![(client, request, Reply::Done)],
        );
        Outcome::Later
    }

    fn remove(&mut self, robot: &str) -> Outcome {
        if self.solving.get(robot).is_some_and(|s| s.running.is_some()) {
            return Outcome::Fail(
                ErrorCode::InvalidArgument,
                format!("robot {robot:?} is being calibrated; remove it afterwards"),
            );
        }
        match self.store.remove(robot) {
            Ok(true) => {
                self.drop_waiting(
                    robot,
                    ErrorCode::UnknownRobot,
                    &format!("robot {robot:?} was removed"),
                );
                self.keys.forget(robot);
                self.auto_tried.remove(robot);
                Outcome::Answer(Reply::Done)
            }
            Ok(false) => unknown_robot(robot),
            Err(e) => Outcome::Fail(ErrorCode::Storage, e.to_string()),
        }
    }

    /// Whether change request `body`, number `request` of `client`, carries the tag of the
    /// robot's key for this client's session, with a request id above the client's previous
    /// change's. If not, answers (unknown robot, unauthorised) and returns `false`; a change
    /// whose id is not above the last one is a replay (or a retransmission of a change already
    /// made) and is dropped unanswered, the first one's answer standing for it.
    pub(super) fn authorised(
        &mut self,
        client: u64,
        request: u64,
        robot: &str,
        body: &Request,
    ) -> bool {
        let Some(r) = self.store.robots.get(robot) else {
            self.unknown_robot(client, request, robot);
            return false;
        };
        let Some(c) = self.clients.get_mut(&client) else {
            return false;
        };
        let authentic = self
            .keys
            .mac(robot, &r.verifier)
            .is_some_and(|k| k.verify_request(&c.session, client, request, body));
        if authentic {
            if request <= c.last_change {
                tracing::debug!(
                    client = %ClientId(client),
                    robot,
                    request,
                    "a change whose request id is not above the client's last one: dropped"
                );
                return false;
            }
            c.last_change = request;
            c.authentic = true;
            return true;
        }
        tracing::warn!(
            client = %ClientId(client),
            robot,
            "request refused: wrong credential"
        );
        self.rewelcome(client);
        let tag = body.tag().copied().unwrap_or_default();
        self.error(
            client,
            request,
            ErrorCode::Unauthorized,
            unauthorised_message(robot, &tag),
        );
        false
    }

    /// Sends a client that has not yet sent anything authentic in this session its `Welcome`
    /// again (at most once a second), ahead of the refusal that follows: a client whose
    /// `Welcome` from a restarted daemon was lost (its reply queue overflowed, or a link dropped
    /// it) signs with its old session, and would otherwise be refused for as long as it lives.
    /// The client library takes the new session from it and sends again what was refused.
    pub(super) fn rewelcome(&mut self, client: u64) {
        let now = Instant::now();
        let Some(c) = self.clients.get_mut(&client) else {
            return;
        };
        if c.authentic
            || c.rewelcomed
                .is_some_and(|t| now - t < Duration::from_secs(1))
        {
            return;
        }
        c.rewelcomed = Some(now);
        let session = c.session;
        self.reply(
            client,
            0,
            Reply::Welcome {
                pid: std::process::id(),
                key: self.keys.public(),
                session,
            },
        );
    }

    pub(super) fn unknown_robot(&mut self, client: u64, request: u64, robot: &str) {
        self.answer(client, request, unknown_robot(robot));
    }

    pub(super) fn status(&self) -> Status {
        let mut robots: Vec<RobotStatus> = self
            .store
            .robots
            .values()
            .map(|r| RobotStatus {
                name: r.name.clone(),
                samples: r.samples.len() as u64,
                max_samples: self.cfg.max_samples_per_robot as u64,
                model_version: r.current,
                solving: self
                    .solving
                    .get(&r.name)
                    .is_some_and(|s| s.running.is_some()),
                batches: r.batches,
                rejected: self.rejected.get(&r.name).copied().unwrap_or(0),
                damaged_records: r.damaged_records,
                health: watch::health(r),
                policy: r.policy.to_wire(),
            })
            .collect();
        robots.sort_by(|a, b| a.name.cmp(&b.name));
        Status {
            protocol: PROTOCOL_VERSION,
            clients: self.clients.len() as u32,
            robots,
            storage: self.storage.clone(),
        }
    }

    pub(super) fn register(
        &mut self,
        robot: String,
        model: String,
        verifier: wire::PublicKey,
    ) -> Outcome {
        if let Err(e) = wire::check_robot_name(&robot) {
            return Outcome::Fail(ErrorCode::InvalidArgument, e);
        }
        // A low-order point (all zeros among them) would give a MAC key everyone knows.
        if verifier == Credential::NONE.verifier() || !self.keys.usable(&verifier) {
            return Outcome::Fail(
                ErrorCode::InvalidArgument,
                format!(
                    "register {robot:?}: the verifier is not a usable public key (the credential must not be all zeros)"
                ),
            );
        }
        let nominal = match parse_model(&model, &format!("register {robot}: model")) {
            Ok(m) => m,
            Err(e) => return Outcome::Fail(ErrorCode::InvalidModel, e.to_string()),
        };
        if let Some(r) = self.store.robots.get(&robot) {
            if r.verifier != verifier {
                // Checked before the model, so a caller without the credential learns nothing
                // of the robot but that it exists.
                return Outcome::Fail(
                    ErrorCode::Unauthorized,
                    format!(
                        "robot {robot:?} is already registered by another process (its credential differs)"
                    ),
                );
            }
            if model_to_json(&r.nominal) == model_to_json(&nominal) {
                return Outcome::Answer(Reply::Done);
            }
            return Outcome::Fail(
                ErrorCode::InvalidModel,
                format!(
                    "robot {robot:?} is registered with another nominal model; remove it first"
                ),
            );
        }
        if self.store.robots.len() >= self.cfg.max_robots {
            return Outcome::Fail(
                ErrorCode::Limit,
                format!(
                    "the daemon holds its limit of {} robots",
                    self.cfg.max_robots
                ),
            );
        }
        match self.store.register(&robot, &nominal, verifier) {
            Ok(()) => {
                tracing::info!(robot = %robot, joints = nominal.dof(), "robot registered");
                Outcome::Answer(Reply::Done)
            }
            Err(e) => Outcome::Fail(ErrorCode::Storage, e.to_string()),
        }
    }
}

/// What a request comes to: answered now by [`Daemon::handle_request`]'s one dispatcher, or
/// later (once a change is durable, when a solve ends), or never (a client leaving).
pub(super) enum Outcome {
    Answer(Reply),
    Fail(ErrorCode, String),
    Later,
}

/// The answer to a request for a robot that is not registered.
pub(super) fn unknown_robot(robot: &str) -> Outcome {
    Outcome::Fail(
        ErrorCode::UnknownRobot,
        format!("no robot named {robot:?} is registered"),
    )
}

/// A client id as logs and service names write it (16 hex digits).
#[derive(Clone, Copy)]
pub(super) struct ClientId(pub u64);

impl std::fmt::Display for ClientId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}
