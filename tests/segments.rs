//! A namespace's iceoryx2 segments in `/dev/shm` (`poe_<namespace>.*`) and the daemon's own
//! directories, against another user and against damage, end to end: real `poe-calib serve`,
//! `status` and `link` processes, another user played by uid 65534 (`nobody`).
//!
//! iceoryx2 0.10 makes its global management segment (`..global_mgmt`) writable by all, spins
//! for ever (a 1 ms sleep loop) on a segment of length zero, and believes whatever another user
//! wrote into a segment. So a client and the daemon refuse, before they make a node, a segment
//! of another user or one that stays empty, naming the file and saying to remove it; after the
//! node they close the namespace's segments to 0600. Every run of a process that could hang is
//! bounded: a regression fails the test instead of hanging the suite.

use crate::daemon::{connect, Served};
use crate::util::{Daemon, TestEnv, TestNs};
use poe_calib_proto::wire::Namespace;
use std::io::Read;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_poe-calib");
/// The other user: `nobody`.
const NOBODY: u32 = 65534;
/// What a refusal may take at most: the check waits 500 ms for an empty segment to fill, so
/// anything near this bound is a hang, not slowness.
const PROMPT: Duration = Duration::from_secs(4);
/// When a bounded child is killed and the test fails as hung.
const HUNG: Duration = Duration::from_secs(20);

fn me() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// Whether this process may play another user (chown, setuid): root. Otherwise the test is
/// skipped, except under CI, where it fails.
fn can_play_another_user(test: &str) -> bool {
    if me() == 0 {
        return true;
    }
    crate::link::skip_or_fail_under_ci(&format!("{test}: playing uid {NOBODY} needs root"));
    false
}

/// The namespace's files in /dev/shm: path and metadata (of the file itself, not a link's
/// target) of every name starting with its prefix.
fn segments(ns: &Namespace) -> Vec<(PathBuf, std::fs::Metadata)> {
    let prefix = ns.prefix();
    let mut v: Vec<_> = std::fs::read_dir("/dev/shm")
        .expect("/dev/shm")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .filter_map(|e| Some((e.path(), std::fs::symlink_metadata(e.path()).ok()?)))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The namespace's global management segment, once it exists (waits up to 30 s).
fn global_mgmt(ns: &Namespace) -> PathBuf {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some((p, _)) = segments(ns)
            .into_iter()
            .find(|(p, _)| p.to_string_lossy().ends_with(".global_mgmt"))
        {
            return p;
        }
        assert!(
            Instant::now() < deadline,
            "namespace {:?} never got a global_mgmt segment: {:?}",
            ns.name(),
            segments(ns).iter().map(|s| &s.0).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Makes `path` a file of length zero (creating it 0600 if it is gone): what a crash between
/// creating and sizing a segment leaves, or a truncation.
fn truncate(path: &Path) {
    std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .expect("truncate the segment");
    assert_eq!(std::fs::metadata(path).unwrap().len(), 0);
}

/// Gives back to this user, when it drops, whatever of a namespace's files and runtime
/// directory a test gave to another user (so that a failing test leaves nothing of nobody's
/// behind), and with `remove` removes the namespace's leftovers too (for a namespace without a
/// `TestNs`, once its processes are gone).
struct Reclaim {
    ns: Namespace,
    remove: bool,
}

impl Reclaim {
    fn give_back(ns: &Namespace) -> Reclaim {
        Reclaim {
            ns: ns.clone(),
            remove: false,
        }
    }
}

impl Drop for Reclaim {
    fn drop(&mut self) {
        for (p, _) in segments(&self.ns) {
            let _ = std::os::unix::fs::lchown(&p, Some(me()), Some(me()));
        }
        let root = self.ns.root_path();
        if root.exists() {
            let _ = std::os::unix::fs::lchown(&root, Some(me()), Some(me()));
            let _ = std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o700));
        }
        if self.remove {
            self.ns.remove_leftovers();
        }
    }
}

/// Makes `dir` and what is missing above it, 0700.
fn private_dir(dir: &Path) {
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .unwrap();
}

/// The binary, with the environment that could steer it cleared.
fn poe(args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args)
        .env_remove("RUST_LOG")
        .env_remove("POE_CALIB_LOG")
        .env_remove("POE_CALIB_NAMESPACE")
        .env_remove("POE_CALIB_TIMEOUT");
    c
}

/// How a bounded child ended.
struct Ran {
    ok: bool,
    stderr: String,
    took: Duration,
}

/// Runs `cmd` to its end, or kills it after `HUNG` and fails the test as hung (so that a
/// regression to iceoryx2's endless wait cannot hang the suite).
fn run_bounded(mut cmd: Command, what: &str) -> Ran {
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let started = Instant::now();
    let mut child = cmd.spawn().expect("spawn");
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let out = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let err = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    loop {
        if let Some(st) = child.try_wait().expect("wait") {
            let took = started.elapsed();
            let _ = out.join();
            return Ran {
                ok: st.success(),
                stderr: err.join().unwrap(),
                took,
            };
        }
        if started.elapsed() > HUNG {
            let _ = child.kill();
            let _ = child.wait();
            let _ = out.join();
            panic!(
                "{what} hung: still running after {HUNG:?}, killed; its stderr:\n{}",
                err.join().unwrap()
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Runs `cmd`, which must refuse (exit non-zero) within `PROMPT`; returns its stderr.
fn refuses(cmd: Command, what: &str) -> (String, Duration) {
    let r = run_bounded(cmd, what);
    assert!(
        !r.ok,
        "{what} should have refused; its stderr:\n{}",
        r.stderr
    );
    assert!(
        r.took < PROMPT,
        "{what} refused only after {:?} (bound {PROMPT:?}): {}",
        r.took,
        r.stderr
    );
    eprintln!("{what}: refused in {} ms", r.took.as_millis());
    (r.stderr, r.took)
}

/// `poe-calib status --namespace NS --timeout 5`.
fn status(ns: &Namespace) -> Command {
    poe(&["status", "--namespace", ns.name(), "--timeout", "5"])
}

/// `poe-calib serve --namespace NS --data-dir DIR`.
fn serve(ns: &Namespace, data: &Path) -> Command {
    let mut c = poe(&["serve", "--namespace", ns.name(), "--data-dir"]);
    c.arg(data);
    c
}

/// The message names the file and tells to remove it.
fn assert_names_for_removal(msg: &str, file: &Path) {
    let f = file.display().to_string();
    assert!(msg.contains(&f), "the message should name {f}: {msg}");
    assert!(
        msg.contains(&format!("rm {f}")) && msg.contains("remove it"),
        "the message should say to remove {f}: {msg}"
    );
}

/// A command run as uid/gid `NOBODY` (no supplementary groups), from `/`.
fn as_nobody(program: &str) -> Command {
    let mut c = Command::new(program);
    c.uid(NOBODY).gid(NOBODY).current_dir("/");
    c
}

/// The files among `files` that uid `NOBODY` can open for reading or for writing (`true >>`
/// opens for appending and writes nothing, so the files are left as they are).
fn openable_by_nobody(files: &[PathBuf]) -> Vec<String> {
    let out = as_nobody("sh")
        .arg("-c")
        .arg(
            r#"for f; do if (cat "$f" >/dev/null) 2>/dev/null || (true >>"$f") 2>/dev/null; then echo "$f"; fi; done"#,
        )
        .arg("sh")
        .args(files)
        .output()
        .expect("sh as nobody");
    assert!(out.status.success(), "{out:?}");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_string)
        .collect()
}

/// A `poe-calib serve` of uid `NOBODY` in namespace `ns`, with its own runtime and data
/// directory (as another user on the same machine who picked the same namespace name):
/// killed when it drops.
struct ForeignDaemon {
    child: Child,
    dir: tempfile::TempDir,
}

impl ForeignDaemon {
    fn start(ns: &Namespace) -> ForeignDaemon {
        let dir = tempfile::Builder::new()
            .prefix("poe-calib-nobody-")
            .tempdir()
            .unwrap();
        std::os::unix::fs::chown(dir.path(), Some(NOBODY), Some(NOBODY)).unwrap();
        // The binary where nobody can run it (the build directory may be closed to others).
        let runs = |bin: &Path| {
            as_nobody(&bin.display().to_string())
                .arg("--version")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        };
        let mut bin = PathBuf::from(BIN);
        if !runs(&bin) {
            let copy = dir.path().join("poe-calib");
            std::fs::copy(BIN, &copy).unwrap();
            std::fs::set_permissions(&copy, std::fs::Permissions::from_mode(0o755)).unwrap();
            assert!(runs(&copy), "uid {NOBODY} cannot run {}", copy.display());
            bin = copy;
        }
        let log = std::fs::File::create(dir.path().join("serve.log")).unwrap();
        let child = as_nobody(&bin.display().to_string())
            .args(["serve", "--namespace", ns.name(), "--data-dir"])
            .arg(dir.path().join("data"))
            .env("POE_CALIB_RUNTIME_DIR", dir.path().join("run"))
            .env("HOME", dir.path())
            .env_remove("XDG_RUNTIME_DIR")
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn serve as nobody");
        let d = ForeignDaemon { child, dir };
        // Up once its global management segment is there, its own and closed.
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let gm = segments(ns)
                .into_iter()
                .find(|(p, _)| p.to_string_lossy().ends_with(".global_mgmt"));
            if let Some((_, m)) = gm {
                if m.uid() == NOBODY && m.len() > 0 && m.mode() & 0o077 == 0 {
                    return d;
                }
            }
            assert!(
                Instant::now() < deadline,
                "nobody's daemon never made its segments: {}",
                d.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("serve.log")).unwrap_or_default()
    }
}

impl Drop for ForeignDaemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Catches a namespace segment that another user can read or write: iceoryx2 0.10 makes its
/// global management segment 0666, and another user who wrote into it made every later client
/// fail (`UnableToGenerateUniqueNodeId`). With a daemon and clients up, every segment must be
/// this user's and have no group or other permission bits, and `nobody` must be unable to open
/// any of them.
#[test]
fn the_namespace_segments_are_closed_to_other_users() {
    let srv = Served::start("segclosed", &[]);
    let _reclaim = Reclaim::give_back(&srv.ns.ns);
    // A client of this process stays connected, and the CLI's comes and goes.
    let client = srv.client();
    let r = run_bounded(status(&srv.ns.ns), "status");
    assert!(r.ok, "status: {}", r.stderr);
    let gm = global_mgmt(&srv.ns.ns);
    let segs = segments(&srv.ns.ns);
    assert!(
        segs.len() >= 2,
        "a daemon and two clients have more than one segment: {segs:?}"
    );
    for (p, m) in &segs {
        assert!(m.is_file(), "{} is not a regular file", p.display());
        assert_eq!(m.uid(), me(), "{} is another user's", p.display());
        assert_eq!(
            m.mode() & 0o077,
            0,
            "{} is open to others: mode {:o}",
            p.display(),
            m.mode() & 0o777
        );
    }
    eprintln!(
        "{} segments, all {:o} or tighter; global_mgmt {} mode {:o}",
        segs.len(),
        0o600,
        gm.display(),
        std::fs::metadata(&gm).unwrap().mode() & 0o777
    );
    if can_play_another_user("the_namespace_segments_are_closed_to_other_users") {
        let files: Vec<PathBuf> = segs.iter().map(|s| s.0.clone()).collect();
        assert_eq!(
            openable_by_nobody(&files),
            Vec::<String>::new(),
            "uid {NOBODY} can open these segments"
        );
    }
    // And the namespace still works for this user.
    drop(client);
    let r = run_bounded(status(&srv.ns.ns), "status");
    assert!(r.ok, "status afterwards: {}", r.stderr);
}

/// Catches the endless wait of iceoryx2 0.10 on a segment of length zero (a truncated global
/// management segment, or one left by a process that died while making it): before the fix a
/// client and `serve` spun on it for ever. Now a client (while the daemon runs) and `serve`
/// (once it is stopped) refuse within a few seconds, naming the file and saying to remove it;
/// once it is removed, the namespace serves again.
#[test]
fn a_truncated_segment_is_named_within_seconds_not_spun_on() {
    let mut srv = Served::start("segtrunc", &[]);
    let ns = srv.ns.ns.clone();
    let _reclaim = Reclaim::give_back(&ns);
    drop(connect(&srv.ns));
    let gm = global_mgmt(&ns);

    // Truncated under a running daemon: a new client names it.
    truncate(&gm);
    let (msg, _) = refuses(status(&ns), "status on a truncated global_mgmt");
    assert!(msg.contains("is empty"), "{msg}");
    assert_names_for_removal(&msg, &gm);
    // The daemon itself is not brought down by it.
    assert!(
        Path::new(&format!("/proc/{}", srv.d.pid())).exists(),
        "the daemon died: {}",
        srv.d.log()
    );

    // The daemon stopped; the empty file is what the next start finds.
    srv.d.terminate();
    truncate(&gm);
    let (msg, _) = refuses(
        serve(&ns, &srv.env.path("data")),
        "serve on a truncated global_mgmt",
    );
    assert!(msg.contains("is empty"), "{msg}");
    assert_names_for_removal(&msg, &gm);

    // Doing what the message says makes the namespace work again.
    std::fs::remove_file(&gm).unwrap();
    srv.d.restart();
    drop(connect(&srv.ns));
    let r = run_bounded(status(&ns), "status after the removal");
    assert!(r.ok, "{}", r.stderr);
}

/// Catches a check without patience: a segment being made is empty for an instant, and a
/// client or daemon that refused it at once would fail at random when it starts while another
/// process of the namespace makes a segment. One that fills within the settle time (500 ms)
/// is waited for.
#[test]
fn a_segment_still_being_made_is_waited_for_not_refused() {
    let env = TestEnv::new("segmaking");
    let ns = TestNs::new();
    let _reclaim = Reclaim::give_back(&ns.ns);
    let making = PathBuf::from(format!("/dev/shm/{}being_made", ns.ns.prefix()));
    truncate(&making);
    let d = Daemon::start(&ns, &env.path("data"), &[]);
    // `serve` reaches its check some 15 ms after it starts: so it finds the segment empty, and
    // has to wait for it.
    std::thread::sleep(Duration::from_millis(200));
    std::fs::write(&making, [0u8; 64]).unwrap();
    drop(connect(&ns));
    assert!(!d.log().contains("is empty"), "{}", d.log());
}

/// Catches trust in another user's segment: whatever another user wrote into a segment of the
/// namespace iceoryx2 would believe. A file planted by `nobody` under the namespace's prefix
/// makes a client refuse while the daemon runs, and `serve` refuses a global management
/// segment given to `nobody`; both name the file and the user, and say to remove it. Given back,
/// the namespace serves again.
#[test]
fn a_segment_of_another_user_is_refused_naming_it() {
    if !can_play_another_user("a_segment_of_another_user_is_refused_naming_it") {
        return;
    }
    let mut srv = Served::start("segforeign", &[]);
    let ns = srv.ns.ns.clone();
    let _reclaim = Reclaim::give_back(&ns);
    drop(connect(&srv.ns));
    let gm = global_mgmt(&ns);

    // Planted by nobody while the daemon runs (/dev/shm is open to all users).
    let planted = PathBuf::from(format!("/dev/shm/{}planted", ns.prefix()));
    let st = as_nobody("sh")
        .args(["-c", r#"printf 'not a segment' >"$1""#, "sh"])
        .arg(&planted)
        .status()
        .unwrap();
    assert!(st.success());
    assert_eq!(std::fs::metadata(&planted).unwrap().uid(), NOBODY);
    let (msg, _) = refuses(status(&ns), "status with nobody's file in the namespace");
    assert!(msg.contains(&format!("belongs to user {NOBODY}")), "{msg}");
    assert_names_for_removal(&msg, &planted);
    std::fs::remove_file(&planted).unwrap();
    let r = run_bounded(status(&ns), "status once it is removed");
    assert!(r.ok, "{}", r.stderr);

    // The global management segment of another user: the next daemon refuses to start.
    srv.d.terminate();
    let gm_len = std::fs::metadata(&gm).unwrap().len();
    std::os::unix::fs::chown(&gm, Some(NOBODY), Some(NOBODY)).unwrap();
    let (msg, _) = refuses(
        serve(&ns, &srv.env.path("data")),
        "serve with nobody's global_mgmt",
    );
    assert!(msg.contains(&format!("belongs to user {NOBODY}")), "{msg}");
    assert_names_for_removal(&msg, &gm);
    // Refused, not touched.
    let m = std::fs::metadata(&gm).unwrap();
    assert_eq!((m.uid(), m.len()), (NOBODY, gm_len));

    // Given back, the namespace serves again.
    std::os::unix::fs::chown(&gm, Some(me()), Some(me())).unwrap();
    srv.d.restart();
    drop(connect(&srv.ns));
}

/// Catches a daemon that joins another user's namespace of the same name: two users on one
/// machine who both run namespace `X` share the `/dev/shm/poe_X.*` names (their runtime
/// directories differ). `nobody` serving `X` first, this user's `serve` on `X` refuses, naming
/// one of nobody's segments, instead of building on segments nobody controls.
#[test]
fn another_users_daemon_on_the_same_namespace_name_is_named_not_joined() {
    if !can_play_another_user("another_users_daemon_on_the_same_namespace_name_is_named_not_joined")
    {
        return;
    }
    let env = TestEnv::new("segsame");
    let ns = TestNs::new();
    let _reclaim = Reclaim::give_back(&ns.ns);
    let theirs = ForeignDaemon::start(&ns.ns);
    let (msg, _) = refuses(
        serve(&ns.ns, &env.path("data")),
        "serve beside nobody's daemon of the same namespace name",
    );
    assert!(msg.contains(&format!("belongs to user {NOBODY}")), "{msg}");
    let named = segments(&ns.ns)
        .into_iter()
        .find(|(p, _)| msg.contains(&p.display().to_string()))
        .unwrap_or_else(|| panic!("the message names none of nobody's segments: {msg}"));
    assert_eq!(named.1.uid(), NOBODY);
    // Nobody's daemon was left alone: its segments are still its own and closed.
    for (p, m) in segments(&ns.ns) {
        assert_eq!(m.uid(), NOBODY, "{}", p.display());
        assert_eq!(m.mode() & 0o077, 0, "{}", p.display());
    }
    assert!(
        !theirs.log().contains("error"),
        "nobody's daemon: {}",
        theirs.log()
    );
}

/// Catches a prefix match that reaches into another namespace: namespace names may contain
/// `_`, so `poe_X_` is also the start of every segment of namespace `X_b`. Another user serving
/// `X_b` must not stop this user's daemon on `X` (nor should `X`'s checks name, chmod or remove
/// `X_b`'s segments).
#[test]
fn the_segments_of_a_namespace_extending_the_name_are_not_this_ones() {
    if !can_play_another_user("the_segments_of_a_namespace_extending_the_name_are_not_this_ones") {
        return;
    }
    let env = TestEnv::new("segsibling");
    let ns = TestNs::new();
    let sibling = Namespace::new(&format!("{}_b", ns.name())).unwrap();
    sibling.remove_leftovers();
    let _reclaim_sibling = Reclaim {
        ns: sibling.clone(),
        remove: true,
    };
    let _reclaim = Reclaim::give_back(&ns.ns);
    let theirs = ForeignDaemon::start(&sibling);
    let mut d = Daemon::start(&ns, &env.path("data"), &[]);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let r = run_bounded(status(&ns.ns), "status");
        if r.ok {
            break;
        }
        assert!(
            Instant::now() < deadline && !d.log().contains("error:"),
            "the daemon of {:?} never served beside nobody's {:?}: {}\nits log: {}",
            ns.name(),
            sibling.name(),
            r.stderr,
            d.log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    d.terminate();
    for (p, m) in segments(&sibling) {
        assert_eq!(m.uid(), NOBODY, "{}", p.display());
    }
    drop(theirs);
}

/// Catches refusals that read badly: the messages are long sentences, and a lost line
/// continuation in their source puts runs of spaces into them (`or use                  another
/// namespace`). What the user reads must be one line of single-spaced prose.
#[test]
fn the_segment_refusals_read_as_single_spaced_prose() {
    let env = TestEnv::new("segprose");
    let ns = TestNs::new();
    let _reclaim = Reclaim::give_back(&ns.ns);
    let empty = PathBuf::from(format!("/dev/shm/{}empty", ns.ns.prefix()));
    truncate(&empty);
    let (msg, _) = refuses(
        serve(&ns.ns, &env.path("data")),
        "serve on an empty segment",
    );
    let mut msgs = vec![msg];
    if me() == 0 {
        std::fs::write(&empty, b"x").unwrap();
        std::os::unix::fs::chown(&empty, Some(NOBODY), Some(NOBODY)).unwrap();
        let (msg, _) = refuses(
            serve(&ns.ns, &env.path("data")),
            "serve on nobody's segment",
        );
        msgs.push(msg);
    }
    for msg in msgs {
        let line = msg
            .lines()
            .find(|l| l.contains("iceoryx2 segment"))
            .unwrap_or_else(|| panic!("no refusal in: {msg}"));
        assert!(
            !line.contains("  "),
            "the refusal has a run of spaces in it: {line:?}"
        );
    }
}

/// A running `poe-calib link --namespace NS` on loopback, killed when it drops.
struct Link {
    child: Child,
    log: PathBuf,
}

impl Link {
    fn start(ns: &Namespace, env: &TestEnv) -> Link {
        let log = env.path("link.log");
        let child = poe(&[
            "link",
            "--namespace",
            ns.name(),
            "--listen",
            "tcp/127.0.0.1:0",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("spawn link");
        Link { child, log }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Catches `poe-calib link` left out of the closing: it makes a node like a client, so when it
/// is the first process of the namespace (a robot's host runs the link before any client) it
/// makes the global management segment, 0666 in iceoryx2 0.10, and must close it to 0600 as
/// the daemon and the clients do. (Left open, it outlives the link, and another user's write
/// into it makes the next daemon fail with `UnableToGenerateUniqueNodeId`.)
#[test]
fn a_link_closes_the_segments_it_makes() {
    let env = TestEnv::new("seglink");
    let ns = TestNs::new();
    let _reclaim = Reclaim::give_back(&ns.ns);
    let mut link = Link::start(&ns.ns, &env);
    let deadline = Instant::now() + Duration::from_secs(30);
    while !link.log().contains("listening on") {
        if let Ok(Some(st)) = link.child.try_wait() {
            panic!("the link ended ({st}): {}", link.log());
        }
        assert!(
            Instant::now() < deadline,
            "the link never came up: {}",
            link.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let gm = global_mgmt(&ns.ns);
    for (p, m) in segments(&ns.ns) {
        assert_eq!(m.uid(), me(), "{}", p.display());
        assert_eq!(
            m.mode() & 0o077,
            0,
            "the link left {} open to others: mode {:o}",
            p.display(),
            m.mode() & 0o777
        );
    }
    drop(link);
    if let Ok(m) = std::fs::metadata(&gm) {
        assert_eq!(
            m.mode() & 0o077,
            0,
            "after the link, {} is {:o}",
            gm.display(),
            m.mode() & 0o777
        );
    }
}

/// Catches `poe-calib link` left out of the segment check: on a truncated global management
/// segment it waited without end and without a word, as the daemon and the clients did before
/// their fix. It must refuse within seconds, naming the file.
#[test]
fn a_link_names_a_truncated_segment_not_spins_on_it() {
    let mut srv = Served::start("seglinktrunc", &[]);
    let ns = srv.ns.ns.clone();
    let _reclaim = Reclaim::give_back(&ns);
    drop(connect(&srv.ns));
    let gm = global_mgmt(&ns);
    srv.d.terminate();
    truncate(&gm);
    let (msg, _) = refuses(
        poe(&[
            "link",
            "--namespace",
            ns.name(),
            "--listen",
            "tcp/127.0.0.1:0",
        ]),
        "link on a truncated global_mgmt",
    );
    assert_names_for_removal(&msg, &gm);
}

/// Catches a daemon that builds on a runtime directory another user made (and can write into:
/// replace its lock, plant files iceoryx2 reads) or a data directory of another user (who could
/// read the robots' models and verifiers or change them). `serve` refuses either, saying whose
/// it is, and changes neither.
#[test]
fn directories_of_another_user_are_refused_by_serve() {
    if !can_play_another_user("directories_of_another_user_are_refused_by_serve") {
        return;
    }
    let env = TestEnv::new("segdirs");
    let ns = TestNs::new();
    let _reclaim = Reclaim::give_back(&ns.ns);
    let root = ns.ns.root_path();
    private_dir(&root);
    std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o777)).unwrap();
    std::os::unix::fs::chown(&root, Some(NOBODY), Some(NOBODY)).unwrap();
    let (msg, _) = refuses(
        serve(&ns.ns, &env.path("data")),
        "serve on nobody's runtime directory",
    );
    assert!(msg.contains(&root.display().to_string()), "{msg}");
    assert!(
        msg.contains(&format!("owned by user {NOBODY}")),
        "the message should say whose it is: {msg}"
    );
    let m = std::fs::metadata(&root).unwrap();
    assert_eq!(
        (m.uid(), m.mode() & 0o777),
        (NOBODY, 0o777),
        "left as it was"
    );
    assert!(
        segments(&ns.ns).is_empty(),
        "refused before any segment was made: {:?}",
        segments(&ns.ns)
    );
    assert!(
        !env.path("data").exists(),
        "refused before the data directory was made"
    );

    // Our runtime directory again, but the data directory is nobody's.
    std::fs::remove_dir_all(&root).unwrap();
    let data = env.path("theirs");
    std::fs::create_dir(&data).unwrap();
    std::fs::set_permissions(&data, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::os::unix::fs::chown(&data, Some(NOBODY), Some(NOBODY)).unwrap();
    let (msg, _) = refuses(serve(&ns.ns, &data), "serve on nobody's data directory");
    assert!(msg.contains(&data.display().to_string()), "{msg}");
    assert!(
        msg.contains(&format!("data directory is owned by user {NOBODY}")),
        "{msg}"
    );
    let m = std::fs::metadata(&data).unwrap();
    assert_eq!(
        (m.uid(), m.mode() & 0o777),
        (NOBODY, 0o700),
        "left as it was"
    );
    assert_eq!(
        std::fs::read_dir(&data).unwrap().count(),
        0,
        "nothing was written into it"
    );
}

/// Catches a daemon that runs in directories of its own that others may write into (a umask
/// of 0, a careless `mkdir -m 777`): it closes the runtime directory and the data directory to
/// 0700 as it starts, and says so in its log.
#[test]
fn open_directories_of_our_own_are_closed_by_serve() {
    let env = TestEnv::new("segowndirs");
    let ns = TestNs::new();
    let _reclaim = Reclaim::give_back(&ns.ns);
    let root = ns.ns.root_path();
    let data = env.path("data");
    for dir in [&root, &data] {
        private_dir(dir);
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    }
    let d = Daemon::start(&ns, &data, &[]);
    drop(connect(&ns));
    for dir in [&root, &data] {
        let mode = std::fs::metadata(dir).unwrap().mode() & 0o777;
        assert_eq!(mode, 0o700, "{} is {mode:o}", dir.display());
    }
    assert!(
        d.log().contains("was writable by other users; made 0700"),
        "the log says the runtime directory was closed: {}",
        d.log()
    );
}
