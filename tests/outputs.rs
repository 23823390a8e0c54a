//! Every `--json` output names its format first, as `docs/OUTPUTS.md` lists them, and the
//! document lists every format the verbs print.

use crate::daemon::Served;
use std::collections::BTreeSet;

/// The first key of a `--json` output and its value.
fn format_of(out: &str) -> String {
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    let o = v
        .as_object()
        .unwrap_or_else(|| panic!("not an object: {out}"));
    let (k, f) = o.iter().next().expect("a key");
    assert_eq!(k, "format", "the first key: {out}");
    f.as_str().expect("a string").to_string()
}

#[test]
fn every_json_output_names_its_documented_format_first() {
    let mut srv = Served::start("outputs", &[]);
    let (env, n) = (&srv.env, srv.ns.name().to_string());
    let root = env!("CARGO_MANIFEST_DIR");
    let p = |f: &str| env.path(f).display().to_string();
    let seen = std::cell::RefCell::new(BTreeSet::new());
    let json = |args: &[&str], want: &str| {
        let out = env.ok(args);
        let got = format_of(&out);
        assert_eq!(got, want, "poe-calib {args:?}");
        seen.borrow_mut().insert(got);
        out
    };
    json(&["builtin", "--json"], "poe-calib-builtins/1");
    env.ok(&[
        "simulate",
        "--truth",
        "puma560-actual",
        "--poses",
        "30",
        "--out",
        &p("d.json"),
    ]);
    env.ok(&[
        "simulate",
        "--truth",
        "puma560-actual",
        "--poses",
        "10",
        "--seed",
        "2",
        "--out",
        &p("v.json"),
    ]);
    json(
        &[
            "solve",
            "--model",
            "puma560-nominal",
            "--data",
            &p("d.json"),
            "--out",
            &p("c.json"),
            "--report",
            &p("r.json"),
            "--truth",
            "puma560-actual",
            "--json",
        ],
        "poe-calib-solve/1",
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("r.json")).unwrap()).unwrap();
    assert_eq!(
        report["format"], "poe-calib-solve/1",
        "the --report file too"
    );
    json(
        &[
            "report",
            "--model",
            "puma560-nominal",
            "--calibrated",
            &p("c.json"),
            "--data",
            &p("d.json"),
            "--validate",
            &p("v.json"),
            "--out",
            &p("r.html"),
            "--json",
        ],
        "poe-calib-report/1",
    );
    json(
        &[
            "plan",
            "--model",
            "puma560-nominal",
            "--count",
            "5",
            "--candidates",
            "50",
            "--json",
        ],
        "poe-calib-plan/1",
    );
    json(
        &[
            "reproduce",
            "fig4",
            "--seeds",
            "1",
            "--max-m",
            "8",
            "--out",
            &p("f.svg"),
            "--json",
        ],
        "poe-calib-fig4/1",
    );
    let urdf = format!("{root}/tests/data/urdf/ur5_robot.urdf");
    json(
        &[
            "import",
            "--urdf",
            &urdf,
            "--tip",
            "tool0",
            "--out",
            &p("ur5.json"),
            "--json",
        ],
        "poe-calib-import/1",
    );
    json(
        &[
            "export",
            "--model",
            &p("ur5.json"),
            "--urdf",
            &urdf,
            "--tip",
            "tool0",
            "--out",
            &p("ur5.urdf"),
            "--json",
        ],
        "poe-calib-export/1",
    );
    json(
        &[
            "export",
            "--model",
            "puma560-actual",
            "--out",
            &p("p.urdf"),
            "--json",
        ],
        "poe-calib-export/1",
    );
    let mut import = crate::util::cmm_import_args(&p("cmm.json"));
    import.push("--json".into());
    json(&sv(&import), "poe-calib-import-data/1");
    json(
        &[
            "bench",
            "--sections",
            "solver",
            "--sizes",
            "20",
            "--min-time",
            "0.05",
            "--json",
        ],
        "poe-calib-bench/1",
    );
    json(
        &["demo", "--robots", "1", "--checks", "2", "--json"],
        "poe-calib-demo/1",
    );

    // The daemon's verbs.
    let ns = ["--namespace", n.as_str()];
    fn sv(v: &[String]) -> Vec<&str> {
        v.iter().map(String::as_str).collect()
    }
    let (data, checks, page) = (p("d.json"), p("cmm.json"), p("a.html"));
    let with = |a: &[&str]| -> Vec<String> { a.iter().chain(&ns).map(|x| x.to_string()).collect() };
    let reg = json(
        &sv(&with(&[
            "register",
            "--robot",
            "o",
            "--model",
            "puma560-nominal",
            "--json",
        ])),
        "poe-calib-register/1",
    );
    let reg: serde_json::Value = serde_json::from_str(&reg).unwrap();
    let cred = reg["credential"].as_str().unwrap().to_string();
    let c = ["--robot", "o", "--credential", cred.as_str()];
    let change = |a: &[&str]| -> Vec<String> {
        a.iter()
            .chain(&ns)
            .chain(&c)
            .map(|x| x.to_string())
            .collect()
    };
    json(
        &sv(&change(&["push", "--data", &data, "--json"])),
        "poe-calib-push/1",
    );
    json(
        &sv(&change(&["calibrate", "--json"])),
        "poe-calib-calibrate/1",
    );
    json(
        &sv(&change(&["push", "--check", "--data", &checks, "--json"])),
        "poe-calib-check/1",
    );
    json(
        &sv(&with(&["history", "--robot", "o", "--json"])),
        "poe-calib-history/1",
    );
    json(&sv(&with(&["status", "--json"])), "poe-calib-status/1");
    json(
        &sv(&change(&["policy", "--keep", "1000", "--json"])),
        "poe-calib-policy/1",
    );
    json(
        &sv(&with(&["report", "--robot", "o", "--out", &page, "--json"])),
        "poe-calib-accuracy-report/1",
    );
    json(
        &sv(&with(&[
            "load",
            "--robots",
            "1",
            "--threads",
            "--duration",
            "0.3",
            "--json",
        ])),
        "poe-calib-load/1",
    );
    // A watcher in another process, and an event for it: a rollback, repeated until heard.
    let mut watch = std::process::Command::new(env!("CARGO_BIN_EXE_poe-calib"))
        .args(with(&[
            "watch",
            "--json",
            "--count",
            "1",
            "--seconds",
            "30",
        ]))
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t = std::time::Instant::now();
    while watch.try_wait().unwrap().is_none() && t.elapsed().as_secs() < 20 {
        env.ok(&sv(&change(&["rollback", "--version", "1"])));
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let out = watch.wait_with_output().unwrap();
    assert_eq!(
        format_of(
            String::from_utf8_lossy(&out.stdout)
                .lines()
                .next()
                .unwrap_or("{}")
        ),
        "poe-calib-event/1"
    );
    seen.borrow_mut().insert("poe-calib-event/1".to_string());
    srv.d.terminate();
    json(
        &["verify", "--data-dir", &p("data"), "--json"],
        "poe-calib-verify/1",
    );

    // docs/OUTPUTS.md lists exactly the formats printed.
    let doc = std::fs::read_to_string(format!("{root}/docs/OUTPUTS.md")).unwrap();
    let documented: BTreeSet<String> = doc
        .split('`')
        .filter(|w| w.starts_with("poe-calib-") && w.contains('/'))
        .map(String::from)
        .collect();
    let mut documented = documented;
    documented.remove("poe-calib-<verb>/<n>");
    assert_eq!(
        documented,
        seen.into_inner(),
        "documented formats against printed ones"
    );
}
