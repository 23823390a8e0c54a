//! Opening the protocol's iceoryx2 services with the limits both sides agree on. Client and
//! daemon call the same functions, so a service opens whichever side comes first.

use crate::wire::{self, BatchHeader, SampleRecord};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

/// The shared control service (and the per-client reply services): `[u8]` payloads.
pub type BytesService = publish_subscribe::PortFactory<ipc::Service, [u8], ()>;
/// A client's batch service.
pub type BatchService = publish_subscribe::PortFactory<ipc::Service, [SampleRecord], BatchHeader>;
/// An event service.
pub type EventService = event::PortFactory<ipc::Service>;

fn err<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> String {
    move |e| format!("{what}: {e:?}")
}

/// Ports of each kind a client's own services admit: the client's and the daemon's, plus room for
/// an iceoryx2 link that bridges the service to another host (it adds a port on each side).
pub const PER_CLIENT_PORTS: usize = 4;

/// A service name.
pub fn name(s: &str) -> Result<ServiceName, String> {
    ServiceName::new(s).map_err(err("service name"))
}

/// Opens or creates the shared control service.
pub fn open_control(node: &Node<ipc::Service>, name: &ServiceName) -> Result<BytesService, String> {
    node.service_builder(name)
        .publish_subscribe::<[u8]>()
        .max_publishers(wire::MAX_CLIENTS + 4)
        .max_subscribers(2)
        .max_nodes(wire::MAX_CLIENTS + 8)
        .subscriber_max_buffer_size(wire::CONTROL_BUFFER)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(err("control service"))
}

/// Who opens a client's own service: the client, which creates it if missing, or the daemon
/// (or a link), which only opens what the client made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Opener {
    /// The client: open or create.
    Client,
    /// The daemon or a link: open only.
    Daemon,
}

/// Opens or creates the daemon's wake-up event (named like the control service).
pub fn open_wake(node: &Node<ipc::Service>, name: &ServiceName) -> Result<EventService, String> {
    node.service_builder(name)
        .event()
        .max_notifiers(wire::MAX_CLIENTS + 64)
        .max_listeners(2)
        .max_nodes(wire::MAX_CLIENTS + 72)
        .open_or_create()
        .map_err(err("wake event"))
}

/// Opens a client's batch service; the client creates it if missing ([`Opener`]).
pub fn open_batch_service(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    by: Opener,
) -> Result<BatchService, String> {
    let b = node
        .service_builder(name)
        .publish_subscribe::<[SampleRecord]>()
        .user_header::<BatchHeader>()
        .max_publishers(PER_CLIENT_PORTS)
        .max_subscribers(PER_CLIENT_PORTS)
        .max_nodes(2 * PER_CLIENT_PORTS)
        .subscriber_max_buffer_size(wire::BATCH_BUFFER)
        .enable_safe_overflow(false);
    if by == Opener::Client {
        b.open_or_create().map_err(err("batch service"))
    } else {
        b.open().map_err(err("batch service"))
    }
}

/// The builder of a client's own `[u8]` service (request or reply): the per-client port limits
/// and a subscriber queue of `buffer`.
fn per_client_bytes(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    buffer: usize,
) -> iceoryx2::service::builder::publish_subscribe::Builder<[u8], (), ipc::Service> {
    node.service_builder(name)
        .publish_subscribe::<[u8]>()
        .max_publishers(PER_CLIENT_PORTS)
        .max_subscribers(PER_CLIENT_PORTS)
        .max_nodes(2 * PER_CLIENT_PORTS)
        .subscriber_max_buffer_size(buffer)
}

/// Opens a client's request service; the client creates it if missing ([`Opener`]).
pub fn open_request_service(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    by: Opener,
) -> Result<BytesService, String> {
    let b = per_client_bytes(node, name, wire::REQUEST_BUFFER).enable_safe_overflow(false);
    if by == Opener::Client {
        b.open_or_create().map_err(err("request service"))
    } else {
        b.open().map_err(err("request service"))
    }
}

/// Opens a client's reply service; the client creates it if missing ([`Opener`]).
pub fn open_reply_service(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    by: Opener,
) -> Result<BytesService, String> {
    let b = per_client_bytes(node, name, wire::REPLY_BUFFER);
    if by == Opener::Client {
        // The client's replies overwrite the oldest when it does not read: a stalled client
        // never holds the daemon up.
        b.enable_safe_overflow(true)
            .open_or_create()
            .map_err(err("reply service"))
    } else {
        // The daemon does not insist on the overflow mode: a mirror of the service made by an
        // iceoryx2 link (another host's client) has the link's defaults, and the daemon's reply
        // publisher discards rather than waits either way.
        b.open().map_err(err("reply service"))
    }
}

/// Opens a client's reply event; the client creates it if missing ([`Opener`]).
pub fn open_reply_event(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    by: Opener,
) -> Result<EventService, String> {
    let b = node
        .service_builder(name)
        .event()
        .max_notifiers(PER_CLIENT_PORTS)
        .max_listeners(PER_CLIENT_PORTS)
        .max_nodes(2 * PER_CLIENT_PORTS);
    if by == Opener::Client {
        b.open_or_create().map_err(err("reply event"))
    } else {
        b.open().map_err(err("reply event"))
    }
}

/// Opens or creates the daemon's event service ([`wire::EVENTS_SERVICE`]): one publisher, the
/// daemon; up to [`wire::MAX_WATCHERS`] watchers, each with its own queue that overflows safely.
pub fn open_events(node: &Node<ipc::Service>) -> Result<BytesService, String> {
    node.service_builder(&name(wire::EVENTS_SERVICE)?)
        .publish_subscribe::<[u8]>()
        .max_publishers(2)
        .max_subscribers(wire::MAX_WATCHERS)
        .max_nodes(wire::MAX_WATCHERS + 4)
        .subscriber_max_buffer_size(wire::EVENTS_BUFFER)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(err("events service"))
}

/// Opens or creates the event service paired with [`open_events`], notified after each event.
pub fn open_events_event(node: &Node<ipc::Service>) -> Result<EventService, String> {
    node.service_builder(&name(wire::EVENTS_SERVICE)?)
        .event()
        .max_notifiers(2)
        .max_listeners(wire::MAX_WATCHERS)
        .max_nodes(wire::MAX_WATCHERS + 4)
        .open_or_create()
        .map_err(err("events event"))
}
