//! `poe-calib link`: the iceoryx2 Zenoh link for one namespace, so that robot processes on other
//! hosts reach the daemon with the unchanged client library.
//!
//! Each host runs a link for its local namespace; the links find each other over Zenoh and
//! mirror each other's poe-calib services: a remote client's control messages, batches and
//! wake-ups appear on the daemon's host as if local, and the daemon's replies go back. The link
//! is upstream's (`iceoryx2-link` with the Zenoh carrier, a prototype in iceoryx2 0.10). It carries
//! publish-subscribe and events, which is all the protocol uses.
//!
//! Mirrors of another host's services take the local iceoryx2 defaults, so the link sets those
//! to what every poe-calib service asks for (the control service's 516 publishers among them).
//! Only services whose names start with one of `services` (default `poe-calib/`) are carried,
//! and of the per-client services only remote clients' ([`Carried`]). The loop ([`forward`])
//! and the settings are described for users in `docs/LINK.md`; what it works around upstream
//! in `docs/UPSTREAM.md`.

use anyhow::{bail, Context, Result};
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;
use poe_calib_proto::wait;
use poe_calib_proto::wire::{self, Namespace};
use serde::Deserialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `link`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The local namespace to link (default $POE_CALIB_NAMESPACE, else "default").
    #[arg(long)]
    namespace: Option<String>,
    /// A TOML file with any of: mode, listen, connect, multicast_scouting, services,
    /// zenoh_config (the command-line options override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A Zenoh configuration file (JSON5, as every Zenoh tool reads it): lease, keep-alive,
    /// reconnection, timeouts, endpoints... The link's own options, where given, replace its
    /// mode, endpoints and multicast scouting. docs/LINK.md has settings for flaky networks.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Zenoh mode: peer (default), client or router.
    #[arg(long)]
    mode: Option<String>,
    /// Zenoh endpoints to listen on, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoints to connect to, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Find peers by UDP multicast too (off by default: name the endpoints).
    #[arg(long)]
    multicast_scouting: bool,
    /// Service-name prefixes to carry (repeatable; default poe-calib/).
    #[arg(long)]
    services: Vec<String>,
}

/// The TOML file of `--config`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct LinkFile {
    mode: Option<String>,
    #[serde(default)]
    listen: Vec<String>,
    #[serde(default)]
    connect: Vec<String>,
    multicast_scouting: Option<bool>,
    #[serde(default)]
    services: Vec<String>,
    /// Relative to the TOML file's directory.
    zenoh_config: Option<PathBuf>,
}

/// The link's settings after the file and the command line. `None` and empty lists leave the
/// Zenoh file's value, else poe-calib's default (peer, no endpoints, no multicast scouting).
#[derive(Debug, PartialEq)]
struct Settings {
    zenoh_file: Option<PathBuf>,
    mode: Option<String>,
    listen: Vec<String>,
    connect: Vec<String>,
    multicast_scouting: Option<bool>,
    services: Vec<String>,
}

fn settings(a: &Args) -> Result<Settings> {
    let file = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let mut f =
                toml::from_str::<LinkFile>(&text).with_context(|| format!("{}", p.display()))?;
            let dir = p.parent().unwrap_or(std::path::Path::new(""));
            f.zenoh_config = f.zenoh_config.map(|z| dir.join(z));
            f
        }
        None => LinkFile::default(),
    };
    let pick = |cli: &Vec<String>, file: &Vec<String>| {
        if cli.is_empty() {
            file.clone()
        } else {
            cli.clone()
        }
    };
    let s = Settings {
        zenoh_file: a.zenoh_config.clone().or(file.zenoh_config),
        mode: a.mode.clone().or(file.mode),
        listen: pick(&a.listen, &file.listen),
        connect: pick(&a.connect, &file.connect),
        multicast_scouting: if a.multicast_scouting {
            Some(true)
        } else {
            file.multicast_scouting
        },
        services: {
            let s = pick(&a.services, &file.services);
            if s.is_empty() {
                vec!["poe-calib/".into()]
            } else {
                s
            }
        },
    };
    if let Some(m) = &s.mode {
        if !["peer", "client", "router"].contains(&m.as_str()) {
            bail!("mode {m:?}: use peer, client or router");
        }
    }
    Ok(s)
}

/// Where the link listens and connects, and how it scouts, as Zenoh will run it.
#[derive(Debug, PartialEq)]
struct Reach {
    mode: String,
    listen: Vec<String>,
    connect: Vec<String>,
    multicast_scouting: bool,
}

/// The Zenoh configuration: the `--zenoh-config` file (or Zenoh's defaults), then the link's
/// own settings where given, then poe-calib's defaults for what neither set.
fn zenoh_config(s: &Settings) -> Result<(zenoh::Config, Reach)> {
    let (mut zc, given) = match &s.zenoh_file {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let zc = zenoh::Config::from_json5(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            let v: serde_json::Value =
                json5::from_str(&text).with_context(|| format!("{}", p.display()))?;
            (zc, v)
        }
        None => (zenoh::Config::default(), serde_json::Value::Null),
    };
    let in_file = |path: &[&str]| path.iter().try_fold(&given, |v, k| v.get(k)).is_some();
    let json = |v: &Vec<String>| serde_json::to_string(v).unwrap();
    let set = |zc: &mut zenoh::Config, key: &str, value: String| {
        zc.insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("zenoh configuration {key} = {value}: {e}"))
    };
    match &s.mode {
        Some(m) => set(&mut zc, "mode", format!("{m:?}"))?,
        None if !in_file(&["mode"]) => set(&mut zc, "mode", "\"peer\"".into())?,
        None => {}
    }
    for (key, path, given) in [
        ("listen/endpoints", ["listen", "endpoints"], &s.listen),
        ("connect/endpoints", ["connect", "endpoints"], &s.connect),
    ] {
        if !given.is_empty() || !in_file(&path) {
            set(&mut zc, key, json(given))?;
        }
    }
    match s.multicast_scouting {
        Some(on) => set(&mut zc, "scouting/multicast/enabled", on.to_string())?,
        None if !in_file(&["scouting", "multicast", "enabled"]) => {
            set(&mut zc, "scouting/multicast/enabled", "false".into())?
        }
        None => {}
    }
    // Zenoh drops a "droppable" message (every put, by default) when its transmit queue stays
    // full for a moment (1 ms, 50 ms for a fragmented one): a burst of batches (4096 samples
    // each, some 800 kB) then lost one about once in 20 pushes of 100 k samples, which the
    // client resends only after a second. The link's queue holds 16 batches of 64 kB rather
    // than 2, and a put waits up to 50 ms (a fragmented one 1 s) before it is dropped. Puts stay
    // droppable: a blocking put would hold the link's one thread, and every other host's
    // traffic with it, for as long as one host is unreachable; a dropping one holds it once
    // (Zenoh then drops at once while the queue stays full), and the client resends.
    if !in_file(&["transport", "link", "tx", "queue", "size", "data"]) {
        set(&mut zc, "transport/link/tx/queue/size/data", "16".into())?;
    }
    let drop_key = [
        "transport",
        "link",
        "tx",
        "queue",
        "congestion_control",
        "drop",
    ];
    for (leaf, us) in [
        ("wait_before_drop", "50000"),
        ("max_wait_before_drop_fragments", "1000000"),
    ] {
        let path = [&drop_key[..], &[leaf]].concat();
        if !in_file(&path) {
            set(&mut zc, &path.join("/"), us.into())?;
        }
    }
    let read = |key: &str| -> serde_json::Value {
        zc.get_json(key)
            .ok()
            .and_then(|j| serde_json::from_str(&j).ok())
            .unwrap_or(serde_json::Value::Null)
    };
    let mode = read("mode").as_str().unwrap_or("peer").to_string();
    // Endpoints may be given per mode ({ router: [...], peer: [...] }).
    let endpoints = |key: &str| -> Vec<String> {
        let v = read(key);
        let v = if v.is_object() { v[&mode].clone() } else { v };
        v.as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|e| e.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default()
    };
    let reach = Reach {
        listen: endpoints("listen/endpoints"),
        connect: endpoints("connect/endpoints"),
        multicast_scouting: read("scouting/multicast/enabled")
            .as_bool()
            .unwrap_or(false),
        mode,
    };
    if reach.listen.is_empty() && reach.connect.is_empty() && !reach.multicast_scouting {
        bail!(
            "the link reaches nobody: give --listen, --connect or --multicast-scouting (or \
             endpoints in the Zenoh configuration)"
        );
    }
    Ok((zc, reach))
}

/// The namespace's iceoryx2 configuration with defaults that admit every poe-calib service, so
/// that the mirrors the link creates (which take the defaults) open for clients and daemon.
fn link_config(ns: &Namespace) -> Result<iceoryx2::config::Config> {
    let mut c = ns.config().map_err(anyhow::Error::msg)?;
    let ps = &mut c.defaults.publish_subscribe;
    ps.max_publishers = wire::MAX_CLIENTS + 4;
    ps.max_subscribers = 8;
    ps.max_nodes = wire::MAX_CLIENTS + 72;
    ps.subscriber_max_buffer_size = wire::CONTROL_BUFFER
        .max(wire::REPLY_BUFFER)
        .max(wire::BATCH_BUFFER)
        .max(wire::REQUEST_BUFFER);
    ps.enable_safe_overflow = false;
    let ev = &mut c.defaults.event;
    ev.max_notifiers = wire::MAX_CLIENTS + 64;
    ev.max_listeners = 8;
    ev.max_nodes = wire::MAX_CLIENTS + 72;
    Ok(c)
}

/// Runs the link until SIGINT/SIGTERM.
pub fn run(a: Args) -> Result<()> {
    let s = settings(&a)?;
    let (zc, reach) = zenoh_config(&s)?;
    let ns = Namespace::resolve(a.namespace.as_deref()).map_err(anyhow::Error::msg)?;
    let config = link_config(&ns)?;
    // Tells the local client verbs that a daemon may be reached through this link
    // (`Namespace::holder`); shared, as several links may serve one namespace.
    std::fs::create_dir_all(ns.root_path())?;
    let lock_path = ns.root_path().join("link.lock");
    let lock = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&lock_path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", lock_path.display()))?;
    lock.lock_shared()
        .map_err(|e| anyhow::anyhow!("{}: {e}", lock_path.display()))?;
    let _link_lock = lock;
    // As the daemon and the clients: a damaged or foreign segment is named, not waited on or
    // trusted, and the namespace's segments are closed to other users once the node exists.
    ns.check_segments(Duration::from_millis(500))
        .map_err(anyhow::Error::msg)?;
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))?;
    ns.close_segments();
    let carrier = ZenohCarrier::create(zc).map_err(|e| anyhow::anyhow!("zenoh session: {e:?}"))?;
    let tunnel = Tunnel::new(carrier, &config);
    let carried = Carried {
        prefixes: s.services.clone(),
        ns: ns.clone(),
        config: config.clone(),
    };
    let mut link = Link::new(node, tunnel).with_filter(move |n: &ServiceName| carried.admits(n));
    let listener = link
        .listener()
        .map_err(|e| anyhow::anyhow!("link wake listener: {e:?}"))?;
    tracing::info!(
        namespace = ns.name(),
        mode = %reach.mode,
        listen = ?reach.listen,
        connect = ?reach.connect,
        multicast_scouting = reach.multicast_scouting,
        services = ?s.services,
        zenoh_config = ?s.zenoh_file,
        "link up"
    );
    eprintln!(
        "poe-calib link: namespace {} ({}), listening on {:?}, connecting to {:?}, carrying {:?}",
        ns.name(),
        reach.mode,
        reach.listen,
        reach.connect,
        s.services
    );
    forward(link, &listener, &ns.root_path())
}

/// The link's loop, until a termination request: forward, list the namespace when due, forward
/// again, wait.
fn forward(
    mut link: Link<ipc::Service, Tunnel<ZenohCarrier>>,
    listener: &iceoryx2::port::listener::Listener<local_threadsafe::Service>,
    root: &std::path::Path,
) -> Result<()> {
    let mut bridging = false;
    let mut scans = Scans::new(root);
    let mut stats = Stats::new();
    let mut last_wake = Instant::now();
    loop {
        // Forward first: what arrived meanwhile must not wait behind a listing.
        stats.propagate(&mut link);
        if scans.due() {
            let t = Instant::now();
            if let Err(e) = link.discover() {
                tracing::warn!("link discovery: {e:?}");
            }
            stats.scanned(t.elapsed());
            // And again, for the samples of services that were just bridged.
            stats.propagate(&mut link);
            let now = !link.bridges().empty();
            if now != bridging {
                tracing::info!(bridging = now, "services bridged with the other side");
                bridging = now;
            }
        }
        // Woken at once by the carrier (offers, data from the other side). Local samples wake
        // nothing, so the link looks for them every POLL_IDLE, and every POLL_ACTIVE for a while
        // after the other side sent something: an answer, or the next request, usually follows
        // within milliseconds. ppoll(2), as a socket timeout would round these up to the
        // kernel's tick; a signal interrupting the wait is only a wake-up.
        let active = last_wake.elapsed() < ACTIVE;
        if wait::wait(listener, if active { POLL_ACTIVE } else { POLL_IDLE }) {
            last_wake = Instant::now();
            stats.wakes += 1;
        }
        stats.report();
        // A termination request ends the link; any other signal only woke it.
        if let Err(iceoryx2::node::NodeWaitFailure::TerminationRequest) =
            link.node().wait(Duration::ZERO)
        {
            tracing::info!("link stopping (signal)");
            return Ok(());
        }
    }
}

/// Which services the link carries: those whose names start with one of `prefixes`, except,
/// on the daemon's host, the per-client services of local clients. Those are read by the daemon
/// next to them; copied across, each of their batches would cross the network for nobody.
///
/// A per-client service is a local client's when a process other than the link and the daemon
/// holds a port on it. A remote client's services appear here only as the link's mirrors, which
/// the link and the daemon hold (the filter sees them before the mirror exists, too). Without a
/// daemon in the namespace (a robot's host) every local client's services are carried: the
/// daemon is on the other side. The decision is made when a service is first seen: start the
/// daemon before the link on its host, or a client that connected in between is carried until
/// it exits (which costs bandwidth, nothing else).
struct Carried {
    prefixes: Vec<String>,
    ns: Namespace,
    config: iceoryx2::config::Config,
}

impl Carried {
    fn admits(&self, name: &ServiceName) -> bool {
        let n = name.as_str();
        if !self.prefixes.iter().any(|p| n.starts_with(p.as_str())) {
            return false;
        }
        if !n.starts_with(wire::CLIENT_SERVICES) {
            return true;
        }
        let Some(daemon) = self.ns.daemon_pid() else {
            return true;
        };
        !self.held_by_others(name, [std::process::id(), daemon])
    }

    /// Whether a process not in `ours` holds a port on the service `name` (of either pattern).
    fn held_by_others(&self, name: &ServiceName, ours: [u32; 2]) -> bool {
        use iceoryx2::node::{NodeState, NodeView};
        use iceoryx2::service::messaging_pattern::MessagingPattern;
        [MessagingPattern::PublishSubscribe, MessagingPattern::Event]
            .into_iter()
            .filter_map(|p| ipc::Service::details(name, &self.config, p).ok().flatten())
            .filter_map(|d| d.dynamic_details)
            .any(|dynamic| {
                dynamic.nodes.iter().any(|node| {
                    let id = match node {
                        NodeState::Alive(view) => view.id(),
                        NodeState::Inaccessible(id) | NodeState::Undefined(id) => id,
                        NodeState::Dead(_) => return false,
                    };
                    id.pid::<ipc::Service>()
                        .is_ok_and(|pid| !ours.contains(&(pid.value() as u32)))
                })
            })
    }
}

/// How long the link waits for the carrier before it looks at the local services again, while
/// nothing came from the other side for [`ACTIVE`] (an idle link costs about 5 % of a core
/// here)...
const POLL_IDLE: Duration = Duration::from_millis(1);
/// ... and for [`ACTIVE`] after something came (a link answering a stream of requests, about
/// 20 %).
const POLL_ACTIVE: Duration = Duration::from_micros(200);
const ACTIVE: Duration = Duration::from_millis(100);

/// When the link lists the namespace for services to bridge. A listing parses every node's
/// file (milliseconds with a few dozen clients), far dearer than a propagation, so the link
/// lists when the namespace changed and otherwise only every [`SCAN_PERIOD`]. A local change
/// (a client's node or services come or go) changes the modification time of the namespace's
/// `nodes` or `services` directory, which a `stat` sees at once. The other side's offers come
/// through the carrier and are picked up by the periodic listing.
struct Scans {
    dirs: [PathBuf; 2],
    stamp: [Option<std::time::SystemTime>; 2],
    last: Option<Instant>,
}

/// The longest time between two listings.
const SCAN_PERIOD: Duration = Duration::from_millis(100);
/// The shortest: a burst of changes (many clients starting) is listed in steps of this.
const SCAN_MIN: Duration = Duration::from_millis(5);

impl Scans {
    fn new(root: &std::path::Path) -> Self {
        Scans {
            dirs: [root.join("nodes"), root.join("services")],
            stamp: [None, None],
            last: None,
        }
    }

    fn stamps(&self) -> [Option<std::time::SystemTime>; 2] {
        self.dirs
            .each_ref()
            .map(|d| std::fs::metadata(d).and_then(|m| m.modified()).ok())
    }

    /// Whether a listing is due; if so, notes the namespace's state it will see.
    fn due(&mut self) -> bool {
        let Some(last) = self.last else {
            self.last = Some(Instant::now());
            self.stamp = self.stamps();
            return true;
        };
        let since = last.elapsed();
        if since < SCAN_MIN {
            return false;
        }
        let now = self.stamps();
        if since >= SCAN_PERIOD || now != self.stamp {
            self.stamp = now;
            self.last = Some(Instant::now());
            return true;
        }
        false
    }
}

/// What the link's loop spent its time on, logged at debug level every ten seconds.
struct Stats {
    since: Instant,
    passes: u64,
    wakes: u64,
    propagate: Duration,
    scans: u64,
    scan: Duration,
}

impl Stats {
    fn new() -> Self {
        Stats {
            since: Instant::now(),
            passes: 0,
            wakes: 0,
            propagate: Duration::ZERO,
            scans: 0,
            scan: Duration::ZERO,
        }
    }

    fn propagate(&mut self, link: &mut Link<ipc::Service, Tunnel<ZenohCarrier>>) {
        let t = Instant::now();
        if let Err(e) = link.propagate() {
            tracing::warn!("link propagation: {e:?}");
        }
        self.propagate += t.elapsed();
        self.passes += 1;
    }

    fn scanned(&mut self, took: Duration) {
        self.scans += 1;
        self.scan += took;
    }

    fn report(&mut self) {
        let span = self.since.elapsed();
        if span < Duration::from_secs(10) {
            return;
        }
        let us = |d: Duration, n: u64| d.as_micros() as u64 / n.max(1);
        tracing::debug!(
            passes_per_s = (self.passes as f64 / span.as_secs_f64()) as u64,
            wakes_per_s = (self.wakes as f64 / span.as_secs_f64()) as u64,
            propagate_us = us(self.propagate, self.passes),
            scans_per_s = (self.scans as f64 / span.as_secs_f64()) as u64,
            scan_us = us(self.scan, self.scans),
            busy_percent =
                ((self.propagate + self.scan).as_secs_f64() / span.as_secs_f64() * 100.0) as u64,
            "link loop"
        );
        *self = Stats::new();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(config: Option<PathBuf>, listen: &[&str]) -> Args {
        Args {
            namespace: None,
            config,
            zenoh_config: None,
            mode: None,
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: vec![],
            multicast_scouting: false,
            services: vec![],
        }
    }

    fn reach(s: &Settings) -> Result<Reach> {
        zenoh_config(s).map(|(_, r)| r)
    }

    #[test]
    fn the_file_is_read_and_the_command_line_wins() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("link.toml");
        std::fs::write(
            &p,
            "mode = \"client\"\nconnect = [\"tcp/10.0.0.1:7447\"]\nservices = [\"poe-calib/v1/\"]\n",
        )
        .unwrap();
        let s = settings(&args(Some(p.clone()), &[])).unwrap();
        assert_eq!(s.mode.as_deref(), Some("client"));
        assert_eq!(s.connect, vec!["tcp/10.0.0.1:7447"]);
        assert_eq!(s.services, vec!["poe-calib/v1/"]);
        let r = reach(&s).unwrap();
        assert_eq!((r.mode.as_str(), r.multicast_scouting), ("client", false));
        let s = settings(&args(Some(p.clone()), &["tcp/0.0.0.0:1"])).unwrap();
        assert_eq!(s.listen, vec!["tcp/0.0.0.0:1"]);
        std::fs::write(&p, "mode = \"peer\"\nlistn = []\n").unwrap();
        let e = format!("{:#}", settings(&args(Some(p), &[])).unwrap_err());
        assert!(e.contains("unknown field `listn`"), "{e}");
        let e = reach(&settings(&args(None, &[])).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("reaches nobody"), "{e}");
    }

    #[test]
    fn a_zenoh_file_is_the_base_and_the_links_own_options_replace_its_endpoints() {
        let dir = tempfile::tempdir().unwrap();
        let z = dir.path().join("zenoh.json5");
        std::fs::write(
            &z,
            "{ mode: 'client', connect: { endpoints: ['tcp/10.0.0.9:7447'] },\n\
             transport: { link: { tx: { lease: 30000 } } } }",
        )
        .unwrap();
        // Named from the link's TOML, relative to it.
        let t = dir.path().join("link.toml");
        std::fs::write(&t, "zenoh_config = \"zenoh.json5\"\n").unwrap();
        let s = settings(&args(Some(t), &[])).unwrap();
        assert_eq!(s.zenoh_file.as_deref(), Some(z.as_path()));
        let (zc, r) = zenoh_config(&s).unwrap();
        assert_eq!(r.mode, "client");
        assert_eq!(r.connect, vec!["tcp/10.0.0.9:7447"]);
        assert!(r.listen.is_empty());
        // What the file does not set takes poe-calib's default, not Zenoh's (multicast on).
        assert!(!r.multicast_scouting);
        assert_eq!(zc.get_json("transport/link/tx/lease").unwrap(), "30000");
        // The link's data waits longer for Zenoh's queue before it is dropped from it.
        assert_eq!(
            zc.get_json("transport/link/tx/queue/size/data").unwrap(),
            "16"
        );
        let drop = zc
            .get_json("transport/link/tx/queue/congestion_control/drop")
            .unwrap();
        assert!(
            drop.contains("\"wait_before_drop\":50000")
                && drop.contains("\"max_wait_before_drop_fragments\":1000000"),
            "{drop}"
        );
        // The command line replaces the file's endpoints and mode.
        let mut a = args(None, &[]);
        a.zenoh_config = Some(z.clone());
        a.connect = vec!["tcp/10.0.0.1:7447".into()];
        a.mode = Some("peer".into());
        let r = reach(&settings(&a).unwrap()).unwrap();
        assert_eq!(r.connect, vec!["tcp/10.0.0.1:7447"]);
        assert_eq!(r.mode, "peer");
        // A mistake in the Zenoh file is named with the file.
        std::fs::write(&z, "{ transport: { link: { tx: { lease: 'soon' } } } }").unwrap();
        let e = format!("{:#}", reach(&settings(&a).unwrap()).unwrap_err());
        assert!(e.contains("zenoh.json5"), "{e}");
    }

    #[test]
    fn the_documented_flaky_network_settings_load() {
        let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs/link-flaky-network.json5");
        let mut a = args(None, &["tcp/0.0.0.0:7447"]);
        a.zenoh_config = Some(p);
        let (zc, r) = zenoh_config(&settings(&a).unwrap()).unwrap();
        assert_eq!(r.listen, vec!["tcp/0.0.0.0:7447"]);
        assert_eq!(zc.get_json("transport/link/tx/lease").unwrap(), "30000");
        let retry = zc.get_json("connect/retry").unwrap();
        assert!(retry.contains("\"period_init_ms\":250"), "{retry}");
    }

    #[test]
    fn zenohs_own_documented_configuration_file_is_read_as_zenoh_reads_it() {
        // The file shipped with zenoh 1.9.0, which users copy and edit (tests/data/zenoh).
        let p =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/zenoh/DEFAULT_CONFIG.json5");
        let mut a = args(None, &[]);
        a.zenoh_config = Some(p);
        a.connect = vec!["tcp/10.0.0.1:7447".into()];
        let (zc, r) = zenoh_config(&settings(&a).unwrap()).unwrap();
        // Its mode and its per-mode listen endpoints stand; the command line's connect replaces
        // its empty list; its multicast scouting (on) stands, as the file sets it.
        assert_eq!(r.mode, "peer");
        assert_eq!(r.listen, vec!["tcp/[::]:0"]);
        assert_eq!(r.connect, vec!["tcp/10.0.0.1:7447"]);
        assert!(r.multicast_scouting);
        // It sets the transmit queue's sizes, so poe-calib's deeper queue does not apply.
        assert_eq!(
            zc.get_json("transport/link/tx/queue/size/data").unwrap(),
            "2"
        );
    }
}
