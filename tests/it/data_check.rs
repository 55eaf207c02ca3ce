//! `go-n3rdet check` run as a user would, on a generated data set and on corrupted copies of it: each kind of
//! problem is reported with its file, errors exit 1, warnings alone exit 0, and `--json` carries the same.

use std::path::{Path, PathBuf};
use std::process::Command;

use go_n3rdet::data::Layout;
use go_n3rdet::data::io::encode_npy_f64;
use go_n3rdet::data::synth::{SynthOptions, generate};

/// Three generated rooms (two train, one val) of 6 views at 64x48.
fn fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let o = SynthOptions {
        scenes: 3,
        views: 6,
        seed: 5,
        width: 64,
        height: 48,
        layout: Layout::Scannet,
        splits: vec!["train".into(), "val".into()],
    };
    generate(dir.path(), &o, &|_, _| {}).unwrap();
    dir
}

fn frame(root: &Path, name: &str) -> PathBuf {
    root.join("posed_images/scene0000_00").join(name)
}

/// Runs `check` on `root` with `--json`: (exit code, stdout, parsed JSON).
fn check(root: &Path) -> (i32, String, serde_json::Value) {
    let json = root.join("report.json");
    let out = Command::new(env!("CARGO_BIN_EXE_go-n3rdet"))
        .args(["--threads", "2", "check", "--data"])
        .arg(root)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let report = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (out.status.code().unwrap(), stdout, report)
}

fn truncate(path: &Path, keep: usize) {
    let bytes = std::fs::read(path).unwrap();
    std::fs::write(path, &bytes[..keep]).unwrap();
}

fn write_pose(path: &Path, rows: [[f64; 4]; 4]) {
    let text: Vec<String> = rows
        .iter()
        .map(|r| r.map(|v| format!("{v}")).join(" "))
        .collect();
    std::fs::write(path, text.join("\n")).unwrap();
}

/// Findings of `severity` in the JSON report, over split lists and scenes.
fn count(report: &serde_json::Value, severity: &str) -> usize {
    let of = |v: &serde_json::Value| {
        v.as_array()
            .unwrap()
            .iter()
            .filter(|f| f["severity"] == severity)
            .count()
    };
    of(&report["split_findings"])
        + report["scenes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| of(&s["findings"]))
            .sum::<usize>()
}

#[test]
fn a_clean_data_set_passes_with_a_summary_per_scene() {
    let dir = fixture();
    let (code, out, report) = check(dir.path());
    assert_eq!(code, 0, "{out}");
    for s in [
        "scene0000_00 (train): 6 frames",
        "scene0002_00 (val): 6 frames",
    ] {
        assert!(out.contains(s), "{out}");
    }
    assert!(out.contains("checked 3 scenes of train, val"), "{out}");
    assert_eq!((count(&report, "error"), count(&report, "warning")), (0, 0));
}

#[test]
fn every_kind_of_problem_is_reported_with_its_file() {
    type Corrupt = fn(&Path);
    // (what is done to a fresh copy, exit code, text that must appear in the report)
    let cases: Vec<(Corrupt, i32, Vec<&str>)> = vec![
        (
            |r| truncate(&frame(r, "00001.png"), 300),
            1,
            vec!["error: ", "00001.png", "cannot decode depth image"],
        ),
        (
            |r| truncate(&frame(r, "00001.jpg"), 400),
            1,
            vec!["error: ", "00001.jpg", "cannot decode"],
        ),
        (
            |r| {
                let mut m = [[0.0; 4]; 4];
                for (i, row) in m.iter_mut().enumerate() {
                    row[i] = if i == 1 { 2.0 } else { 1.0 };
                }
                write_pose(&frame(r, "00002.txt"), m)
            },
            1,
            vec!["error: ", "00002.txt", "the pose is not rigid"],
        ),
        (
            |r| {
                let mut m = [[0.0; 4]; 4];
                for (i, row) in m.iter_mut().enumerate() {
                    row[i] = 1.0;
                }
                m[0][3] = f64::NAN;
                write_pose(&frame(r, "00002.txt"), m)
            },
            0,
            vec!["warning: ", "00002.txt", "non-finite pose"],
        ),
        (
            |r| {
                let small = image::RgbImage::from_pixel(32, 24, image::Rgb([90, 90, 90]));
                let bytes = go_n3rdet::data::io::encode_jpeg(&small, 90);
                std::fs::write(frame(r, "00003.jpg"), bytes).unwrap();
            },
            1,
            vec![
                "00003.jpg",
                "colour image is 32x24, the scene's others are 64x48",
            ],
        ),
        (
            |r| std::fs::remove_file(frame(r, "00003.png")).unwrap(),
            0,
            vec![
                "warning: ",
                "00003.jpg",
                "no depth image, while 5 other frames",
            ],
        ),
        (
            |r| std::fs::remove_file(frame(r, "00004.txt")).unwrap(),
            1,
            vec!["mismatched frame counts: 5 pose files but 6 colour images"],
        ),
        (
            |r| {
                let p = r.join("meta_data/scannetv2_val.txt");
                let text = std::fs::read_to_string(&p).unwrap();
                std::fs::write(&p, format!("{text}\nscene9999_00\n")).unwrap();
            },
            1,
            vec!["scannetv2_val.txt", "lists scene 'scene9999_00'"],
        ),
        (
            |r| {
                let p = frame(r, "intrinsic.txt");
                let text = std::fs::read_to_string(&p).unwrap();
                let neg = format!("-{}", text.trim_start());
                std::fs::write(&p, neg).unwrap();
            },
            1,
            vec!["intrinsic.txt", "fx = -"],
        ),
        (
            |r| {
                let p = r.join("scannet_instance_data/scene0000_00_aligned_bbox.npy");
                std::fs::write(&p, encode_npy_f64(&[2, 6], &[1.0; 12])).unwrap();
            },
            1,
            vec![
                "scene0000_00_aligned_bbox.npy",
                "expected a (K, 7) box array",
            ],
        ),
        (
            |r| {
                let p = r.join("scannet_instance_data/scene0000_00_aligned_bbox.npy");
                let b = [
                    0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 40.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 5.0,
                ];
                std::fs::write(&p, encode_npy_f64(&[2, 7], &b)).unwrap();
            },
            0,
            vec![
                "warning: ",
                "dropped 1 boxes whose nyu40 id is not one of the 18 classes",
            ],
        ),
    ];
    for (i, (corrupt, code, expected)) in cases.into_iter().enumerate() {
        let dir = fixture();
        corrupt(dir.path());
        let (got, out, report) = check(dir.path());
        assert_eq!(got, code, "case {i}: {out}");
        for e in expected {
            assert!(out.contains(e), "case {i}: {out} lacks {e:?}");
        }
        let (errors, warnings) = (count(&report, "error"), count(&report, "warning"));
        assert_eq!(errors > 0, code == 1, "case {i}: {report}");
        assert!(errors + warnings >= 1, "case {i}");
        assert!(
            out.contains(&format!("{errors} error(s), {warnings} warning(s)")),
            "case {i}: {out}"
        );
    }
}

#[test]
fn the_screening_reads_headers_and_catches_truncated_files() {
    use go_n3rdet::data::check::image_header;
    let dir = fixture();
    let (png, jpg) = (
        frame(dir.path(), "00001.png"),
        frame(dir.path(), "00001.jpg"),
    );
    assert_eq!(image_header(&png).unwrap(), (64, 48));
    assert_eq!(image_header(&jpg).unwrap(), (64, 48));
    let len = std::fs::read(&png).unwrap().len();
    truncate(&png, len - 20);
    let e = image_header(&png).unwrap_err().to_string();
    assert!(e.contains("00001.png") && e.contains("truncated"), "{e}");
    let len = std::fs::read(&jpg).unwrap().len();
    truncate(&jpg, len - 100);
    let e = image_header(&jpg).unwrap_err().to_string();
    assert!(e.contains("00001.jpg") && e.contains("truncated"), "{e}");
}
