//! The systemd units in `systemd/`: systemd's own checks (`systemd-analyze verify`, `security
//! --offline=yes`, `systemd-sysusers` and `systemd-tmpfiles` into a scratch root) and the
//! invariants iceoryx2 and the config depend on (one user, RemoveIPC=no, iceoryx2's root shared,
//! no capabilities, which unit may touch the network or a device).
//!
//! systemd's tools need no running systemd for these. Where they are missing the tests say so
//! loudly on stderr and skip that part; under CI (`CI` set) a missing tool is a failure, since CI
//! installs the `systemd` package.

// Test helpers outside #[test] functions: a failed step there is a failed test.
#![allow(clippy::unwrap_used, clippy::panic)]

use planecal::config::{Config, DEFAULT_CONFIG_PATH};
use std::collections::BTreeMap;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The exposure every unit must stay at or below (`systemd-analyze security`, 0–10 scale).
const MAX_EXPOSURE: f64 = 1.5;

/// The four long-running roles: (unit stem, subcommand).
const ROLES: [(&str, &str); 4] = [
    ("planecal-camera", "camera"),
    ("planecal-lidar", "lidar"),
    ("planecal-detector", "detector"),
    ("planecal-solver", "solver"),
];

const BOOT_CHECK: &str = "planecal-boot-check";

fn systemd_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd")
}

fn service_stems() -> Vec<&'static str> {
    ROLES
        .iter()
        .map(|(stem, _)| *stem)
        .chain([BOOT_CHECK])
        .collect()
}

/// Whether a systemd tool runs here; if not, says so loudly, and fails under CI.
fn have_tool(tool: &str) -> bool {
    let ok = Command::new(tool)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        let msg = format!(
            "`{tool}` is not available: the systemd checks of this test are NOT RUN \
             (install the Debian package `systemd`)"
        );
        assert!(
            std::env::var_os("CI").is_none(),
            "{msg} — required under CI"
        );
        eprintln!("\n!!!!!!!! {msg} !!!!!!!!\n");
    }
    ok
}

/// A unit file as (section, key) → values in order (repeated keys accumulate, as systemd's do).
#[derive(Debug)]
struct Unit {
    name: String,
    entries: BTreeMap<(String, String), Vec<String>>,
}

impl Unit {
    fn read(stem: &str, suffix: &str) -> Unit {
        let name = format!("{stem}.{suffix}");
        let text = std::fs::read_to_string(systemd_dir().join(&name)).unwrap();
        let mut entries: BTreeMap<(String, String), Vec<String>> = BTreeMap::new();
        let mut section = String::new();
        for line in text.lines() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
                continue;
            }
            assert!(
                !line.ends_with('\\'),
                "{name}: no continuation lines expected"
            );
            if let Some(s) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                section = s.to_owned();
                continue;
            }
            let (k, v) = line
                .split_once('=')
                .unwrap_or_else(|| panic!("{name}: not key=value: {line}"));
            entries
                .entry((section.clone(), k.trim().to_owned()))
                .or_default()
                .push(v.trim().to_owned());
        }
        Unit { name, entries }
    }

    fn all(&self, key: &str) -> Vec<String> {
        self.entries
            .get(&("Service".to_owned(), key.to_owned()))
            .cloned()
            .unwrap_or_default()
    }

    /// The effective value of a single-valued setting: the last assignment.
    fn last(&self, key: &str) -> Option<String> {
        self.all(key).last().cloned()
    }

    fn unit_all(&self, key: &str) -> Vec<String> {
        self.entries
            .get(&("Unit".to_owned(), key.to_owned()))
            .cloned()
            .unwrap_or_default()
    }

    /// A list setting with systemd's semantics: an empty assignment resets the list.
    fn list(&self, key: &str) -> Vec<String> {
        let mut items = Vec::new();
        for v in self.all(key) {
            if v.is_empty() {
                items.clear();
            } else {
                items.extend(v.split_whitespace().map(str::to_owned));
            }
        }
        items
    }

    fn expect(&self, key: &str, value: &str) {
        assert_eq!(
            self.last(key).as_deref(),
            Some(value),
            "{}: {key}= must be {value:?}",
            self.name
        );
    }

    fn expect_set_empty(&self, key: &str) {
        let all = self.all(key);
        assert!(
            !all.is_empty() && all.iter().all(String::is_empty),
            "{}: {key}= must be assigned, and only the empty value: {all:?}",
            self.name
        );
    }
}

/// Copies the units to a scratch directory with `ExecStart=` pointing at the built binary
/// (`verify` checks that the program exists).
fn units_with_built_binary() -> (tempfile::TempDir, Vec<PathBuf>) {
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_planecal");
    let mut paths = Vec::new();
    for entry in std::fs::read_dir(systemd_dir()).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_owned();
        if !(name.ends_with(".service") || name.ends_with(".target")) {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let out = dir.path().join(&name);
        std::fs::write(&out, text.replace("/usr/bin/planecal", bin)).unwrap();
        paths.push(out);
    }
    paths.sort();
    (dir, paths)
}

#[test]
fn every_unit_file_is_there() {
    for stem in service_stems() {
        assert!(
            systemd_dir().join(format!("{stem}.service")).is_file(),
            "{stem}"
        );
    }
    for f in ["planecal.target", "planecal.tmpfiles", "planecal.sysusers"] {
        assert!(systemd_dir().join(f).is_file(), "{f}");
    }
}

#[test]
fn systemd_analyze_verify_is_clean() {
    if !have_tool("systemd-analyze") {
        return;
    }
    let (dir, paths) = units_with_built_binary();
    assert_eq!(paths.len(), 6, "five services and the target: {paths:?}");
    let out = Command::new("systemd-analyze")
        .args(["verify", "--man=no"])
        .args(&paths)
        .current_dir(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    // Clean means no message at all: an unknown or misspelt directive is only a warning (exit 0).
    assert!(
        out.status.success() && stderr.trim().is_empty() && stdout.trim().is_empty(),
        "systemd-analyze verify: {}\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
}

/// Parses "→ Overall exposure level for NAME: 0.6 SAFE 😀".
fn overall_exposure(report: &str) -> Option<f64> {
    let line = report
        .lines()
        .find(|l| l.contains("Overall exposure level for"))?;
    let (_, rest) = line.rsplit_once(": ")?;
    rest.split_whitespace().next()?.parse().ok()
}

#[test]
fn exposure_parser_reads_systemds_line() {
    let line = "→ Overall exposure level for planecal-lidar.service: 1.2 OK 🙂";
    assert_eq!(overall_exposure(line), Some(1.2));
    assert_eq!(overall_exposure("no such line"), None);
}

#[test]
fn every_service_has_exposure_at_most_1_5() {
    if !have_tool("systemd-analyze") {
        return;
    }
    let (_dir, paths) = units_with_built_binary();
    let mut seen = 0;
    for path in paths.iter().filter(|p| p.extension().unwrap() == "service") {
        let out = Command::new("systemd-analyze")
            .args(["security", "--offline=yes", "--no-pager"])
            .arg(path)
            .output()
            .unwrap();
        let report = String::from_utf8_lossy(&out.stdout);
        let exposure = overall_exposure(&report).unwrap_or_else(|| {
            panic!(
                "{}: no exposure line ({}):\n{report}\n{}",
                path.display(),
                out.status,
                String::from_utf8_lossy(&out.stderr)
            )
        });
        eprintln!(
            "{}: exposure {exposure}",
            path.file_name().unwrap().to_string_lossy()
        );
        assert!(
            exposure <= MAX_EXPOSURE,
            "{}: exposure {exposure} > {MAX_EXPOSURE}:\n{report}",
            path.display()
        );
        seen += 1;
    }
    assert_eq!(seen, 5);
}

#[test]
fn every_service_runs_as_planecal_with_no_privileges_and_keeps_ipc() {
    for stem in service_stems() {
        let u = Unit::read(stem, "service");
        u.expect("User", "planecal");
        u.expect("Group", "planecal");
        // iceoryx2's shared memory must survive any one unit stopping.
        u.expect("RemoveIPC", "no");
        assert!(
            u.last("DynamicUser").is_none_or(|v| v == "no"),
            "{}",
            u.name
        );
        u.expect("NoNewPrivileges", "yes");
        u.expect_set_empty("CapabilityBoundingSet");
        u.expect_set_empty("AmbientCapabilities");
        u.expect("UMask", "0077");
        u.expect("ProtectSystem", "strict");
        u.expect("ProtectHome", "yes");
        u.expect("PrivateTmp", "yes");
        u.expect("DevicePolicy", "closed");
        for key in [
            "ProtectKernelTunables",
            "ProtectKernelModules",
            "ProtectKernelLogs",
            "ProtectControlGroups",
            "ProtectClock",
            "ProtectHostname",
            "RestrictNamespaces",
            "LockPersonality",
            "MemoryDenyWriteExecute",
            "RestrictRealtime",
            "RestrictSUIDSGID",
        ] {
            u.expect(key, "yes");
        }
        u.expect("SystemCallArchitectures", "native");
        assert_eq!(
            u.all("SystemCallFilter"),
            ["@system-service", "~@privileged @resources"],
            "{}",
            u.name
        );
        u.expect("IPAddressDeny", "any");
        u.expect("NotifyAccess", "main");
        // iceoryx2's root is shared by all: never private, always writable.
        assert!(
            u.list("ReadWritePaths")
                .contains(&"/run/planecal".to_owned()),
            "{}",
            u.name
        );
        u.expect("RuntimeDirectory", "planecal");
        u.expect("RuntimeDirectoryPreserve", "yes");
        assert!(u.last("PrivateIPC").is_none_or(|v| v == "no"), "{}", u.name);
    }
}

#[test]
fn the_roles_are_notify_services_with_a_watchdog() {
    for (stem, subcommand) in ROLES {
        let u = Unit::read(stem, "service");
        u.expect("Type", "notify");
        let watchdog = u.last("WatchdogSec").unwrap_or_default();
        let secs: f64 = watchdog.trim_end_matches('s').parse().unwrap();
        assert!(
            secs > 0.0 && secs <= 60.0,
            "{}: WatchdogSec={watchdog}",
            u.name
        );
        u.expect(
            "ExecStart",
            &format!("/usr/bin/planecal {subcommand} --config {DEFAULT_CONFIG_PATH}"),
        );
        u.expect("Restart", "on-failure");
        assert_eq!(
            u.unit_all("PartOf"),
            ["planecal.target"],
            "{}: stopping the target stops it",
            u.name
        );
    }
}

#[test]
fn only_the_lidar_has_the_network_and_only_the_camera_a_device() {
    for stem in service_stems() {
        let u = Unit::read(stem, "service");
        let families = u.list("RestrictAddressFamilies");
        let networked = stem == "planecal-lidar" || stem == BOOT_CHECK;
        let with_camera = stem == "planecal-camera" || stem == BOOT_CHECK;
        assert!(families.contains(&"AF_UNIX".to_owned()), "{}", u.name);
        for inet in ["AF_INET", "AF_INET6"] {
            assert_eq!(families.contains(&inet.to_owned()), networked, "{}", u.name);
        }
        assert!(!families.contains(&"AF_PACKET".to_owned()), "{}", u.name);
        assert_eq!(
            u.last("PrivateNetwork").as_deref(),
            Some(if networked { "no" } else { "yes" }),
            "{}",
            u.name
        );
        let allowed = u.list("IPAddressAllow");
        assert_eq!(!allowed.is_empty(), networked, "{}: {allowed:?}", u.name);
        assert!(!allowed.iter().any(|a| a == "any"), "{}", u.name);
        assert_eq!(
            u.last("PrivateDevices").as_deref(),
            Some(if with_camera { "no" } else { "yes" }),
            "{}",
            u.name
        );
        let devices = u.all("DeviceAllow");
        if with_camera {
            assert_eq!(devices, ["char-video4linux rw"], "{}", u.name);
            assert_eq!(u.list("SupplementaryGroups"), ["video"], "{}", u.name);
        } else {
            assert!(devices.is_empty(), "{}: {devices:?}", u.name);
            assert!(u.list("SupplementaryGroups").is_empty(), "{}", u.name);
        }
        // Only the solver and the boot check write state.
        let writes_state = stem == "planecal-solver" || stem == BOOT_CHECK;
        assert_eq!(
            u.list("ReadWritePaths")
                .contains(&"/var/lib/planecal".to_owned()),
            writes_state,
            "{}",
            u.name
        );
    }
}

#[test]
fn boot_check_runs_before_the_roles_and_outlasts_its_configured_timeout() {
    let u = Unit::read(BOOT_CHECK, "service");
    u.expect("Type", "oneshot");
    u.expect(
        "ExecStart",
        &format!("/usr/bin/planecal run --boot-check --config {DEFAULT_CONFIG_PATH}"),
    );
    let before: Vec<String> = u
        .unit_all("Before")
        .iter()
        .flat_map(|v| v.split_whitespace().map(str::to_owned))
        .collect();
    for (stem, _) in ROLES {
        assert!(before.contains(&format!("{stem}.service")), "{before:?}");
    }
    let after = u.unit_all("After").join(" ");
    assert!(after.contains("network-online.target"), "{after}");
    // The unit's own limit must leave the check time to give up cleanly by itself.
    let shipped =
        Config::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config/planecal.toml"))
            .unwrap();
    let limit: f64 = u
        .last("TimeoutStartSec")
        .unwrap()
        .trim_end_matches('s')
        .parse()
        .unwrap();
    assert!(
        limit >= 2.0 * shipped.boot_check.timeout_s,
        "TimeoutStartSec={limit} vs boot_check.timeout_s={}",
        shipped.boot_check.timeout_s
    );
}

#[test]
fn the_target_wants_every_service() {
    let t = Unit::read("planecal", "target");
    let wants: Vec<String> = t
        .unit_all("Wants")
        .iter()
        .flat_map(|v| v.split_whitespace().map(str::to_owned))
        .collect();
    for stem in service_stems() {
        assert!(wants.contains(&format!("{stem}.service")), "{wants:?}");
    }
    assert!(
        t.unit_all("Requires").is_empty(),
        "a failed role must not stop the others"
    );
}

#[test]
fn the_units_directories_are_the_configs() {
    // The shipped config's IPC root and state directory are the ones the units create.
    let shipped =
        Config::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config/planecal.toml"))
            .unwrap();
    assert_eq!(shipped.ipc.root_dir, Path::new("/run/planecal"));
    assert_eq!(shipped.state.dir, Path::new("/var/lib/planecal"));
    let solver = Unit::read("planecal-solver", "service");
    solver.expect("StateDirectory", "planecal");
    let tmpfiles = std::fs::read_to_string(systemd_dir().join("planecal.tmpfiles")).unwrap();
    let lines: Vec<Vec<&str>> = tmpfiles
        .lines()
        .filter(|l| !l.trim_start().starts_with('#') && !l.trim().is_empty())
        .map(|l| l.split_whitespace().collect())
        .collect();
    for dir in ["/run/planecal", "/var/lib/planecal"] {
        assert!(
            lines.contains(&vec!["d", dir, "0700", "planecal", "planecal", "-"]),
            "{dir} missing from planecal.tmpfiles: {lines:?}"
        );
    }
}

/// `systemd-sysusers` and `systemd-tmpfiles` applied to a scratch root: the user exists and the
/// directories are created owner-only and owned by it.
#[test]
fn sysusers_and_tmpfiles_apply_to_a_scratch_root() {
    if !have_tool("systemd-sysusers") || !have_tool("systemd-tmpfiles") {
        return;
    }
    let root = tempfile::tempdir().unwrap();
    std::fs::create_dir(root.path().join("etc")).unwrap();
    let run = |tool: &str, args: &[&str], file: &str| {
        let out = Command::new(tool)
            .arg(format!("--root={}", root.path().display()))
            .args(args)
            .arg(systemd_dir().join(file))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{tool} {file}: {}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run("systemd-sysusers", &[], "planecal.sysusers");
    let passwd = std::fs::read_to_string(root.path().join("etc/passwd")).unwrap();
    let entry = passwd
        .lines()
        .find(|l| l.starts_with("planecal:"))
        .unwrap_or_else(|| panic!("no planecal user in {passwd}"));
    let fields: Vec<&str> = entry.split(':').collect();
    let uid: u32 = fields[2].parse().unwrap();
    assert_eq!(fields[5], "/var/lib/planecal");
    assert!(fields[6].ends_with("nologin"), "{entry}");
    let group = std::fs::read_to_string(root.path().join("etc/group")).unwrap();
    assert!(group.lines().any(|l| l.starts_with("planecal:")), "{group}");

    // Creating directories owned by another user needs root (CI runs as root).
    let probe = root.path().join("probe");
    std::fs::write(&probe, b"").unwrap();
    if std::fs::metadata(&probe).unwrap().uid() != 0 {
        eprintln!("\n!!!!!!!! not root: the tmpfiles half of this test is NOT RUN !!!!!!!!\n");
        return;
    }
    run("systemd-tmpfiles", &["--create"], "planecal.tmpfiles");
    for dir in [
        "run/planecal",
        "var/lib/planecal",
        "var/lib/planecal/history",
    ] {
        let meta = std::fs::metadata(root.path().join(dir)).unwrap();
        assert!(meta.is_dir(), "{dir}");
        assert_eq!(meta.permissions().mode() & 0o7777, 0o700, "{dir}");
        assert_eq!(meta.uid(), uid, "{dir}");
    }
}
