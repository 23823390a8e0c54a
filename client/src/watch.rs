//! Watching the daemon's events: health changes, new versions, rollbacks, automatic
//! recalibrations kept back. Any process in the namespace may watch; it needs no connection to
//! the daemon and no credential (events carry no secret). A watcher that stops reading loses
//! its oldest events (its queue holds [`poe_calib_proto::wire::EVENTS_BUFFER`]), never slows the daemon.
//!
//! ```no_run
//! # use poe_calib_client::Watcher;
//! # use poe_calib_proto::wire::Namespace;
//! let w = Watcher::open(&Namespace::new("default").unwrap()).unwrap();
//! loop {
//!     for e in w.next_events(std::time::Duration::from_secs(1)).unwrap() {
//!         println!("{}: {:?}", e.robot, e.kind);
//!     }
//! }
//! ```

use crate::ClientError;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use poe_calib_proto::services;
use poe_calib_proto::wait::Waiter;
use poe_calib_proto::wire::{codec, Event, Namespace};
use std::time::{Duration, Instant};

/// A subscription to the daemon's events.
pub struct Watcher {
    sub: Subscriber<ipc::Service, [u8], ()>,
    listener: Listener<ipc::Service>,
    /// A link runs in the namespace: look again shortly after a wake-up ([`Waiter`]).
    linked: bool,
    _services: (services::BytesService, services::EventService),
    _node: Node<ipc::Service>,
}

impl Watcher {
    /// Subscribes to the events of the daemon serving `namespace` (the daemon may start
    /// later: the services open whichever side comes first).
    pub fn open(namespace: &Namespace) -> Result<Watcher, ClientError> {
        let cfg = namespace.config().map_err(ClientError::Ipc)?;
        let node = NodeBuilder::new()
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| ClientError::Ipc(format!("node: {e:?}")))?;
        let service = services::open_events(&node).map_err(ClientError::Ipc)?;
        let event = services::open_events_event(&node).map_err(ClientError::Ipc)?;
        let sub = service
            .subscriber_builder()
            .create()
            .map_err(|e| ClientError::Ipc(format!("events subscriber: {e:?}")))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| ClientError::Ipc(format!("events listener: {e:?}")))?;
        Ok(Watcher {
            sub,
            listener,
            linked: namespace.link_running(),
            _services: (service, event),
            _node: node,
        })
    }

    /// The events that arrived, waiting up to `timeout` for the first one (empty if none came).
    pub fn next_events(&self, timeout: Duration) -> Result<Vec<Event>, ClientError> {
        let deadline = Instant::now() + timeout;
        let mut waiter = Waiter::new(self.linked);
        loop {
            let mut out = Vec::new();
            while let Some(s) = self
                .sub
                .receive()
                .map_err(|e| ClientError::Ipc(format!("events receive: {e:?}")))?
            {
                match codec::decode::<Event>(s.payload()) {
                    Ok(e) => out.push(e),
                    Err(e) => tracing::debug!(error = %e, "an undecodable event was dropped"),
                }
            }
            let now = Instant::now();
            if !out.is_empty() || now >= deadline {
                return Ok(out);
            }
            waiter.idle(
                &self.listener,
                (deadline - now).min(Duration::from_millis(100)),
            );
        }
    }
}
