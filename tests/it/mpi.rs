//! Training over MPI (cargo feature `mpi`; docs/distributed.md), driven through `mpirun` as a user would: two
//! ranks of one thread train `tiny` at B = 2 bit for bit as one process of one thread, and evaluate to the same
//! table; a rank killed mid-run
//! ends the job within seconds with its last checkpoint intact, and one process resumes it bit for bit; ranks
//! started with different configs refuse to train, naming both; a truncated image stops the ranks before step 1,
//! named; an ablation dealt out to two ranks gives the table of one process.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use go_n3rdet::train::checkpoint;

const BIN: &str = env!("CARGO_BIN_EXE_go-n3rdet");

fn make_data(dir: &Path) {
    crate::common::train_rooms(dir, 3, 6, 13);
}

/// `go-n3rdet --threads 1 train` of `tiny` at B = 2 on `data` into `out`, with `extra` flags.
fn train_args(data: &Path, out: &Path, steps: u64, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "--threads",
        "1",
        "train",
        "--config",
        "tiny",
        "--batch-size",
        "2",
        "--no-val",
        "--seed",
        "5",
    ]
    .map(String::from)
    .to_vec();
    a.extend(["--data".into(), data.display().to_string()]);
    a.extend(["--out".into(), out.display().to_string()]);
    a.extend(["--steps".into(), steps.to_string()]);
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// `mpirun` on this machine as the tests need it: as root in CI, more ranks than free cores, shared memory
/// without the single-copy mechanism that containers forbid.
fn mpirun() -> Command {
    let mut c = Command::new("mpirun");
    c.args([
        "--allow-run-as-root",
        "--oversubscribe",
        "--mca",
        "btl_vader_single_copy_mechanism",
        "none",
    ]);
    c
}

fn finish(child: Child, limit: Duration, what: &str) -> Output {
    let t = Instant::now();
    let mut child = child;
    while child.try_wait().unwrap().is_none() {
        assert!(t.elapsed() < limit, "{what} still running after {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
    child.wait_with_output().unwrap()
}

fn run(cmd: &mut Command, what: &str) -> Output {
    let child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(child, Duration::from_secs(600), what);
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn newest_checkpoint(run: &Path) -> PathBuf {
    checkpoint::list(&run.join("checkpoints"))
        .last()
        .unwrap()
        .1
        .clone()
}

fn assert_same_weights(a: &Path, b: &Path) {
    let (ca, cb) = (
        checkpoint::load::<f32>(a).unwrap(),
        checkpoint::load::<f32>(b).unwrap(),
    );
    assert_eq!(ca.state, cb.state);
    let mut n = 0;
    for (ea, eb) in ca.store.entries().iter().zip(cb.store.entries()) {
        assert!(ea.value.bit_eq(&eb.value), "{} differs", ea.name);
        n += 1;
    }
    assert!(n > 50);
    for (name, (m, v)) in &ca.moments {
        let (m2, v2) = &cb.moments[name];
        assert!(
            m.iter()
                .zip(m2)
                .chain(v.iter().zip(v2))
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name}"
        );
    }
}

#[test]
fn two_ranks_equal_one_process_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data);
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    run(
        Command::new(BIN).args(train_args(&data, &one, 4, &[])),
        "1 process",
    );
    let out = run(
        mpirun()
            .args(["-np", "2", BIN])
            .args(train_args(&data, &two, 4, &[])),
        "2 ranks",
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("2 processes share each batch"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_same_weights(&newest_checkpoint(&one), &newest_checkpoint(&two));
    // rank 0 alone wrote the log: one line per step, with what it exchanged
    let log = std::fs::read_to_string(two.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 4);
    // as many bytes as the communication model says, plus the per-scene records (a few kB)
    let cfg = go_n3rdet::config::Config::load("tiny").unwrap();
    let (_, store) = go_n3rdet::model::detector::Detector::new::<f32>(&cfg, 0);
    let len = go_n3rdet::train::batch::GradLayout::of(&store).len;
    let model = go_n3rdet::train::batch::gradient_bytes_sent(len, 2, 1, 0, 4);
    assert!(model > 100_000);
    for l in log.lines() {
        let line: serde_json::Value = serde_json::from_str(l).unwrap();
        let sent = line["exchange_bytes"].as_u64().unwrap();
        assert!(
            sent > model && sent < model + 65_536,
            "{sent} bytes against {model}"
        );
    }
    // evaluation shared by 2 ranks prints the table of 1 process (3 scenes: 2 for rank 0, 1 for rank 1)
    let ck = newest_checkpoint(&two).display().to_string();
    let eval = [
        "--threads",
        "1",
        "eval",
        "--checkpoint",
        &ck,
        "--split",
        "train",
        "--data",
    ];
    let data_arg = data.display().to_string();
    let single = run(
        Command::new(BIN).args(eval).arg(&data_arg),
        "eval in 1 process",
    );
    let shared = run(
        mpirun().args(["-np", "2", BIN]).args(eval).arg(&data_arg),
        "eval on 2 ranks",
    );
    let table = String::from_utf8_lossy(&single.stdout).to_string();
    assert!(table.contains("overall"), "{table}");
    assert_eq!(String::from_utf8_lossy(&shared.stdout), table);
}

/// The pid of rank `rank` among the children of `mpirun`'s process `parent`.
fn rank_pid(parent: u32, rank: usize) -> Option<u32> {
    let want = format!("OMPI_COMM_WORLD_RANK={rank}");
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
        let ppid: u32 = stat
            .rsplit(')')
            .next()?
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()?;
        let env = std::fs::read(e.path().join("environ")).ok()?;
        (ppid == parent && env.split(|&b| b == 0).any(|v| v == want.as_bytes())).then_some(pid)
    })
}

#[test]
fn a_killed_rank_ends_the_job_and_one_process_resumes_it_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data);
    let (killed, whole) = (dir.path().join("killed"), dir.path().join("whole"));
    let steps = 12;
    let every = ["--checkpoint-every", "2"];
    let job = mpirun()
        .args(["-np", "2", BIN])
        .args(train_args(&data, &killed, steps, &every))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // wait for the checkpoint of step 4, then kill rank 1
    let t = Instant::now();
    while checkpoint::list(&killed.join("checkpoints"))
        .last()
        .is_none_or(|c| c.0 < 4)
    {
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "no checkpoint of step 4"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let pid = rank_pid(job.id(), 1).expect("rank 1 is a child of mpirun");
    let killed_at = Instant::now();
    Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    let out = finish(job, Duration::from_secs(30), "the job after a killed rank");
    assert!(!out.status.success());
    assert!(killed_at.elapsed() < Duration::from_secs(20));
    let last = newest_checkpoint(&killed);
    let kept = checkpoint::load::<f32>(&last).unwrap();
    assert!(
        kept.state.step >= 4 && kept.state.step < steps,
        "{}",
        kept.state.step
    );
    // one process continues the run of two, and equals a run that was never interrupted
    run(
        Command::new(BIN).args(train_args(&data, &killed, steps, &["--resume"])),
        "resume in 1 process",
    );
    run(
        Command::new(BIN).args(train_args(&data, &whole, steps, &[])),
        "uninterrupted",
    );
    assert_same_weights(&newest_checkpoint(&killed), &newest_checkpoint(&whole));
}

#[test]
fn ranks_with_different_configs_refuse_to_train_and_name_both() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data);
    let other = dir.path().join("other.toml");
    let text = go_n3rdet::config::Config::preset_text("tiny").unwrap();
    std::fs::write(&other, text.replace("lr = 2e-4", "lr = 3e-4")).unwrap();
    let out_dir = dir.path().join("run");
    let mut a = train_args(&data, &out_dir, 2, &[]);
    let mut b = a.clone();
    let i = b.iter().position(|x| x == "tiny").unwrap();
    b[i] = other.display().to_string();
    a.insert(0, BIN.into());
    b.insert(0, BIN.into());
    let child = mpirun()
        .args(["-np", "1"])
        .args(&a)
        .arg(":")
        .args(["-np", "1"])
        .args(&b)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(child, Duration::from_secs(120), "mismatched ranks");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("disagree on the config")
            && err.contains("rank 0 has")
            && err.contains("rank 1 has"),
        "{err}"
    );
    assert!(checkpoint::list(&out_dir.join("checkpoints")).is_empty());
}

#[test]
fn an_ablation_on_two_ranks_writes_the_table_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let args = |out: &Path| -> Vec<String> {
        let o = out.display().to_string();
        [
            "--threads",
            "1",
            "ablate",
            "--base",
            "tiny",
            "--rows",
            "naive",
            "--seeds",
            "2",
            "--steps",
            "3",
            "--scenes",
            "4",
            "--views",
            "6",
            "--out",
            &o,
        ]
        .map(String::from)
        .to_vec()
    };
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    run(Command::new(BIN).args(args(&one)), "ablate in 1 process");
    let out = run(
        mpirun().args(["-np", "2", BIN]).args(args(&two)),
        "ablate on 2 ranks",
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("rank 1]") && err.contains("naive, seed 1"),
        "{err}"
    );
    let maps = |d: &Path| -> Vec<serde_json::Value> {
        let t: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("table.json")).unwrap()).unwrap();
        t["runs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["map"].clone())
            .collect()
    };
    assert_eq!(maps(&one).len(), 2);
    assert_eq!(maps(&one), maps(&two));
}

#[test]
fn bad_data_stops_every_rank_before_step_1_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    make_data(&data);
    let bad = data.join("posed_images/scene0001_00/00003.png");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let out_dir = dir.path().join("run");
    let child = mpirun()
        .args(["-np", "2", BIN])
        .args(train_args(&data, &out_dir, 2, &[]))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(child, Duration::from_secs(120), "ranks on bad data");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains(&bad.display().to_string()) && err.contains("truncated"),
        "{err}"
    );
    assert!(checkpoint::list(&out_dir.join("checkpoints")).is_empty());
}
