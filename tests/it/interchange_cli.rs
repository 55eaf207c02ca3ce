//! Weights export/import round trips, traces, and the command line run as a user would: synth -> train ->
//! eval -> predict -> export -> import -> trace, with their outputs checked.

use std::path::Path;
use std::process::Command;

use go_n3rdet::config::Config;
use go_n3rdet::interchange::{export_weights, import_weights, write_trace};
use go_n3rdet::nn::weights::{FileDtype, read_safetensors};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_go-n3rdet"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let (so, se) = (
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    );
    assert!(out.status.success(), "{cmd:?} failed:\n{so}\n{se}");
    so
}

#[test]
fn export_then_import_gives_the_same_tensors_and_mismatches_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::load("tiny").unwrap();
    let (_, store) = go_n3rdet::model::detector::Detector::new::<f32>(&cfg, 9);
    let w = dir.path().join("w.safetensors");
    let n = export_weights(&store, &cfg, &w, FileDtype::F32).unwrap();
    assert_eq!(n, store.entries().len());
    let back = import_weights::<f32>(&cfg, &w).unwrap();
    for e in store.entries() {
        assert!(back.get(&e.name).bit_eq(&e.value), "{}", e.name);
    }
    // the names are the reference's
    let (arrays, meta) = read_safetensors(&w).unwrap();
    let names: Vec<&str> = arrays.iter().map(|a| a.name.as_str()).collect();
    for want in [
        "backbone.conv1.weight",
        "backbone.layer1.0.bn1.running_mean",
        "neck.lateral_convs.0.conv.weight",
        "neck.fpn_convs.0.conv.bias",
        "bbox_head.conv_cls.weight",
        "bbox_head.scales.0.scale",
    ] {
        assert!(names.contains(&want), "{want} not exported");
    }
    assert_eq!(meta["format"], go_n3rdet::interchange::WEIGHTS_FORMAT);
    // a file for another model: every problem in one message naming the file
    let other = Config::load("small").unwrap();
    let err = import_weights::<f32>(&other, &w).unwrap_err().to_string();
    assert!(
        err.contains("w.safetensors") && err.contains("mis-shaped"),
        "{err}"
    );
}

#[test]
fn traces_are_complete_and_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::load("tiny").unwrap();
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    write_trace::<f64>(&cfg, 4, &a).unwrap();
    write_trace::<f64>(&cfg, 4, &b).unwrap();
    let (arrays, meta) = read_safetensors(&a).unwrap();
    let (again, _) = read_safetensors(&b).unwrap();
    assert_eq!(arrays.len(), again.len());
    for (x, y) in arrays.iter().zip(&again) {
        let bits = |v: &[f64]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert!(
            x.name == y.name && bits(&x.data) == bits(&y.data),
            "{} differs between runs",
            x.name
        );
    }
    assert_eq!(meta["dtype"], "f64");
    let get = |n: &str| {
        arrays
            .iter()
            .find(|x| x.name == n)
            .unwrap_or_else(|| panic!("trace lacks {n}"))
    };
    for n in [
        "input.images",
        "act.backbone.c5",
        "act.neck.p2",
        "act.volume.features",
        "act.volume.peom.offsets",
        "act.neck_3d.out2",
        "act.bbox_head.level0.cls",
        "act.nerf.voxel_opacity",
        "act.nerf.ray_rgb",
        "act.nerf.ray_depth",
    ] {
        assert!(!get(n).data.is_empty());
    }
    let total = get("loss.total").data[0];
    let terms = [
        "cls_loss",
        "bbox_loss",
        "nvs_loss",
        "depth_loss",
        "opacity_loss",
    ];
    let sum: f64 = terms
        .iter()
        .map(|t| get(&format!("loss.{t}")).data[0])
        .sum();
    assert!((total - sum).abs() < 1e-12 && total > 0.0);
    // every module has gradients, with the parameters' shapes
    for prefix in [
        "backbone.layer2",
        "neck.lateral_convs",
        "volume.peom.offset_mlp",
        "volume.peom.pos_encoder",
        "neck_3d",
        "bbox_head.conv_cls",
        "mapping",
        "nerf_mlp.mlp.base",
        "nerf_mlp.mlp.rgb_layer",
    ] {
        let g: Vec<_> = arrays
            .iter()
            .filter(|x| x.name.starts_with(&format!("grad.{prefix}")))
            .collect();
        assert!(!g.is_empty(), "no gradients under {prefix}");
        for x in &g {
            let p = get(&x.name.replacen("grad.", "param.", 1));
            assert_eq!(p.shape, x.shape, "{}", x.name);
        }
        assert!(
            g.iter().any(|x| x.data.iter().any(|v| *v != 0.0)),
            "{prefix} all zero"
        );
    }
    // a frozen stage has no gradient entry
    assert!(
        arrays
            .iter()
            .all(|x| !x.name.starts_with("grad.backbone.layer1."))
    );
}

#[test]
fn the_command_line_from_synth_to_trace() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p);
    run_ok(
        bin()
            .args([
                "--threads",
                "2",
                "synth",
                "--scenes",
                "3",
                "--views",
                "8",
                "--size",
                "64x48",
            ])
            .arg("--out")
            .arg(d("data")),
    );
    let so = run_ok(
        bin()
            .args(["train", "--config", "tiny", "--steps", "3", "--seed", "2"])
            .arg("--data")
            .arg(d("data"))
            .arg("--out")
            .arg(d("run")),
    );
    assert!(so.contains("trained 3 steps"), "{so}");
    let log = std::fs::read_to_string(d("run/log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3);
    let ck = d("run/checkpoints").join(go_n3rdet::train::checkpoint::file_name(3));
    assert!(ck.is_file() && d("run/loss.png").is_file() && d("run/manifest.json").is_file());
    // training again into the same folder without --resume is refused
    let out = bin()
        .args(["train", "--config", "tiny", "--steps", "3"])
        .arg("--data")
        .arg(d("data"))
        .arg("--out")
        .arg(d("run"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume"));

    let so = run_ok(
        bin()
            .arg("eval")
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--data")
            .arg(d("data"))
            .arg("--json")
            .arg(d("m.json")),
    );
    assert!(so.contains("AP@0.25") && so.contains("overall"), "{so}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("m.json")).unwrap()).unwrap();
    let map = m["mAP"][0].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&map));
    assert!(!m["classes"].as_array().unwrap().is_empty());

    run_ok(
        bin()
            .arg("predict")
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--data")
            .arg(d("data"))
            .args(["--scene", "scene0002_00", "--min-score", "0.0"])
            .arg("--out")
            .arg(d("pred")),
    );
    let p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("pred/predictions.json")).unwrap())
            .unwrap();
    assert_eq!(p["scene"], "scene0002_00");
    for det in p["detections"].as_array().unwrap() {
        assert!(
            det["size"]
                .as_array()
                .unwrap()
                .iter()
                .all(|s| s.as_f64().unwrap() > 0.0)
        );
        assert!(det["score"].as_f64().unwrap() > 0.01);
    }
    let img = image::open(d("pred/detections.png")).unwrap();
    assert!(img.width() > 300 && img.height() > 100);

    run_ok(
        bin()
            .arg("export")
            .arg("--checkpoint")
            .arg(&ck)
            .arg("--out")
            .arg(d("w.safetensors")),
    );
    run_ok(
        bin()
            .args(["import", "--config", "tiny"])
            .arg("--weights")
            .arg(d("w.safetensors"))
            .arg("--out")
            .arg(d("imp.safetensors")),
    );
    let a = go_n3rdet::train::checkpoint::load::<f32>(&ck).unwrap();
    let b = go_n3rdet::train::checkpoint::load::<f32>(&d("imp.safetensors")).unwrap();
    for e in a.store.entries() {
        assert!(b.store.get(&e.name).bit_eq(&e.value), "{}", e.name);
    }
    run_ok(
        bin()
            .args(["trace", "--config", "tiny", "--seed", "1"])
            .arg("--out")
            .arg(d("t.safetensors")),
    );
    assert!(
        read_safetensors(Path::new(&d("t.safetensors")))
            .unwrap()
            .0
            .len()
            > 100
    );

    // bad input: a clear one-line error naming the file
    std::fs::write(d("bad.safetensors"), b"not a checkpoint").unwrap();
    let out = bin()
        .arg("eval")
        .arg("--checkpoint")
        .arg(d("bad.safetensors"))
        .arg("--data")
        .arg(d("data"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("bad.safetensors") && e.contains("not a valid safetensors"),
        "{e}"
    );
}

#[test]
fn zero_threads_is_refused() {
    let out = bin().args(["--threads", "0", "info"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--threads") && err.contains("0"), "{err}");
    // and 1 works
    assert!(run_ok(bin().args(["--threads", "1", "info"])).contains("thread"));
}

/// Runs `compare A B` with extra args: (exit code, stdout, stderr).
fn compare(a: &Path, b: &Path, extra: &[&str]) -> (i32, String, String) {
    let out = bin()
        .arg("compare")
        .arg(a)
        .arg(b)
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.code().unwrap(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn compare_finds_the_first_divergence_and_lists_missing_tensors() {
    use go_n3rdet::nn::weights::encode_safetensors;
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config::load("tiny").unwrap();
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    write_trace::<f32>(&cfg, 2, &a).unwrap();
    write_trace::<f32>(&cfg, 2, &b).unwrap();
    // identical traces: every tensor at 0 ULP, exit 0
    let json = dir.path().join("c.json");
    let (code, out, err) = compare(
        &a,
        &b,
        &[
            "--rtol",
            "0",
            "--atol",
            "0",
            "--json",
            json.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("within tolerance"), "{out}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let tensors = report["tensors"].as_array().unwrap();
    assert!(tensors.len() > 100);
    assert!(
        tensors
            .iter()
            .all(|t| t["max_ulp"] == 0 && t["exceeds"] == false)
    );
    // data-flow order: inputs, then parameters, activations, losses, gradients
    let names: Vec<&str> = tensors
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    let first_of = |p: &str| names.iter().position(|n| n.starts_with(p)).unwrap();
    assert!(first_of("input.") < first_of("param.") && first_of("param.") < first_of("act."));
    assert!(first_of("act.") < first_of("loss.") && first_of("loss.") < first_of("grad."));
    assert!(
        names.iter().position(|n| *n == "act.backbone.c2").unwrap()
            < names.iter().position(|n| *n == "act.neck_3d.out0").unwrap()
    );
    // one activation moved by one ULP in B (and one tensor dropped from B)
    let (mut arrays, meta) = read_safetensors(&b).unwrap();
    let target = "act.neck_3d.out0";
    let t = arrays.iter_mut().find(|t| t.name == target).unwrap();
    let v = t.data[5] as f32;
    t.data[5] = f32::from_bits(v.to_bits() + 1) as f64;
    let dropped = "grad.bbox_head.conv_cls.bias";
    arrays.retain(|t| t.name != dropped);
    std::fs::write(
        &b,
        encode_safetensors(&arrays, FileDtype::F32, &meta).unwrap(),
    )
    .unwrap();
    let (code, out, err) = compare(&a, &b, &["--rtol", "0", "--atol", "0"]);
    assert_eq!(code, 1, "{out}");
    assert!(
        err.contains(&format!("1 of {} tensors exceed", tensors.len() - 1))
            && err.contains(&format!("the first in data-flow order is {target}")),
        "{err}"
    );
    let line = out.lines().find(|l| l.starts_with(target)).unwrap();
    assert!(
        line.contains("EXCEEDS") && line.trim_end().ends_with("1  EXCEEDS"),
        "{line}"
    );
    assert!(out.contains(&format!("only in A (1): {dropped}")), "{out}");
    // within a tolerance that allows it, the same pair passes
    let (code, out, _) = compare(&a, &b, &["--rtol", "1e-6"]);
    assert_eq!(code, 0, "{out}");
}
