//! Configs: presets parse and round-trip; unknown keys and impossible values are errors naming the key.
//! Backbone weights: a torchvision-named safetensors file loads, and mismatches are listed.

use go_n3rdet::config::{Config, PRESETS};
use go_n3rdet::model::Detector;
use go_n3rdet::nn::weights::{FileDtype, NamedArray, encode_safetensors};

#[test]
fn presets_parse_validate_and_round_trip() {
    for (name, text) in PRESETS {
        let c = Config::from_toml(text, name).unwrap();
        assert_eq!(&c.name, name);
        let again = Config::from_toml(&c.to_toml(), "round trip").unwrap();
        assert_eq!(c, again);
    }
    assert!(Config::load("tiny").is_ok());
    let e = Config::load("no-such-preset").unwrap_err().to_string();
    assert!(e.contains("no-such-preset") && e.contains("tiny"), "{e}");
}

fn err_for(edit: impl Fn(&str) -> String) -> String {
    let text = edit(Config::preset_text("tiny").unwrap());
    Config::from_toml(&text, "edited.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_configs_name_the_key() {
    let e = err_for(|t| t.replace("[head]\n", "[head]\nconfidence = 3\n"));
    assert!(e.contains("edited.toml") && e.contains("confidence"), "{e}");
    let e = err_for(|t| {
        t.replace(
            "voxel_size = [0.5, 0.5, 0.8]",
            "voxel_size = [0.5, -0.5, 0.8]",
        )
    });
    assert!(e.contains("volume.voxel_size"), "{e}");
    let e = err_for(|t| t.replace("depth = 18", "depth = 20"));
    assert!(e.contains("backbone.depth"), "{e}");
    let e = err_for(|t| t.replace("nerf_target_views = 1", "nerf_target_views = 9"));
    assert!(
        e.contains("data.nerf_target_views") && e.contains("data.n_images"),
        "{e}"
    );
    let e = err_for(|t| t.replace("n_voxels = [12, 12, 4]", "n_voxels = [10, 10, 4]"));
    assert!(e.contains("volume.n_voxels"), "{e}");
    let e = err_for(|t| t.replace("fusion = \"peom\"", "fusion = \"median\""));
    assert!(e.contains("median"), "{e}");
}

#[test]
fn backbone_weights_load_and_mismatches_are_listed() {
    let cfg = Config::load("tiny").unwrap();
    let (_, src) = Detector::new::<f32>(&cfg, 1);
    let mut arrays: Vec<NamedArray> = src
        .entries()
        .iter()
        .filter(|e| e.name.starts_with("backbone."))
        .map(|e| NamedArray {
            name: e.name["backbone.".len()..].to_string(),
            shape: e.value.shape().to_vec(),
            data: e.value.to_f64_vec(),
        })
        .collect();
    arrays.push(NamedArray {
        name: "fc.weight".into(),
        shape: vec![2, 2],
        data: vec![0.0; 4],
    });
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("resnet.safetensors");
    std::fs::write(
        &p,
        encode_safetensors(&arrays, FileDtype::F32, &Default::default()).unwrap(),
    )
    .unwrap();
    let (_, mut dst) = Detector::new::<f32>(&cfg, 2);
    assert_ne!(
        dst.get("backbone.layer2.0.conv1.weight").to_vec(),
        src.get("backbone.layer2.0.conv1.weight").to_vec()
    );
    let n = Detector::load_backbone_weights(&mut dst, &p).unwrap();
    assert!(n > 50);
    for e in src
        .entries()
        .iter()
        .filter(|e| e.name.starts_with("backbone."))
    {
        assert_eq!(dst.get(&e.name).to_vec(), e.value.to_vec(), "{}", e.name);
    }
    // one missing, one unexpected, one mis-shaped: all in one message that names the file
    arrays.retain(|a| a.name != "layer3.0.conv1.weight");
    arrays.push(NamedArray {
        name: "layer9.weight".into(),
        shape: vec![1],
        data: vec![0.0],
    });
    let i = arrays
        .iter()
        .position(|a| a.name == "conv1.weight")
        .unwrap();
    arrays[i] = NamedArray {
        name: "conv1.weight".into(),
        shape: vec![1, 1],
        data: vec![0.0],
    };
    std::fs::write(
        &p,
        encode_safetensors(&arrays, FileDtype::F64, &Default::default()).unwrap(),
    )
    .unwrap();
    let e = Detector::load_backbone_weights(&mut dst, &p)
        .unwrap_err()
        .to_string();
    for part in [
        "resnet.safetensors",
        "missing (1): layer3.0.conv1.weight",
        "unexpected (1): layer9.weight",
        "mis-shaped (1): conv1.weight",
    ] {
        assert!(e.contains(part), "'{e}' should contain '{part}'");
    }
    std::fs::write(&p, b"garbage").unwrap();
    assert!(
        Detector::load_backbone_weights(&mut dst, &p)
            .unwrap_err()
            .to_string()
            .contains("not a valid safetensors")
    );
}

/// `tiny` with `frozen_stages = value` and trainable BN, in config format `format` (None: no `format` key).
fn tiny_frozen(value: i64, format: Option<u32>) -> go_n3rdet::error::Result<Config> {
    let text = Config::preset_text("tiny").unwrap().replace(
        "frozen_stages = 1",
        &format!("frozen_stages = {value}\nnorm_eval = false"),
    );
    assert!(text.contains(&format!("frozen_stages = {value}")));
    let text = match format {
        Some(f) => format!("format = {f}\n{text}"),
        None => text,
    };
    Config::from_toml(&text, "frozen.toml")
}

#[test]
fn frozen_stages_has_mmdet_meaning_and_format_1_keeps_its_old_zero() {
    assert_eq!(tiny_frozen(0, Some(2)).unwrap().backbone.frozen_stages, 0);
    assert_eq!(tiny_frozen(-1, Some(2)).unwrap().backbone.frozen_stages, -1);
    // format 1 (no key): 0 meant "nothing frozen" and is read so
    let old = tiny_frozen(0, None).unwrap();
    assert_eq!((old.backbone.frozen_stages, old.format), (-1, 2));
    assert_eq!(tiny_frozen(1, None).unwrap().backbone.frozen_stages, 1);
    let again = Config::from_toml(&old.to_toml(), "written").unwrap();
    assert_eq!(again, old, "a written config reads back unchanged");
    for bad in [-2, 5] {
        let e = tiny_frozen(bad, Some(2)).unwrap_err().to_string();
        assert!(
            e.contains("frozen.toml") && e.contains("backbone.frozen_stages"),
            "{e}"
        );
    }
    let e = tiny_frozen(1, Some(3)).unwrap_err().to_string();
    assert!(e.contains("format = 3"), "{e}");
}

/// Which backbone BNs update their running statistics in a training pass (batch mode), and which backbone
/// parameters get a gradient.
fn stem_and_layer1_modes(cfg: &Config) -> (bool, bool, bool, bool) {
    use go_n3rdet::nn::Ctx;
    let (det, store) = Detector::new::<f64>(cfg, 3);
    let dir = tempfile::tempdir().unwrap();
    let scene = go_n3rdet::interchange::trace_scene(cfg, 3, dir.path()).unwrap();
    let batch =
        go_n3rdet::data::pipeline::prepare(&scene, &cfg.data, 3, true).expect("trace batch");
    let ctx = Ctx::new(&store, true);
    let out = det.forward(&ctx, &batch);
    out.total_loss().backward();
    let updated = |n: &str| {
        let layer = n.strip_suffix(".running_mean").expect("a running mean");
        ctx.bn_stats.borrow().iter().any(|(b, _)| b == layer)
    };
    let has_grad = |n: &str| {
        store
            .entries()
            .iter()
            .any(|e| e.name == n && e.value.grad().is_some())
    };
    (
        updated("backbone.bn1.running_mean"),
        has_grad("backbone.conv1.weight"),
        updated("backbone.layer1.0.bn1.running_mean"),
        has_grad("backbone.layer1.0.conv1.weight"),
    )
}

#[test]
fn frozen_stages_sets_the_stem_bn_mode_as_mmdet() {
    // -1: nothing frozen, every BN trains with batch statistics
    let c = tiny_frozen(-1, Some(2)).unwrap();
    assert_eq!(stem_and_layer1_modes(&c), (true, true, true, true));
    // 0: the stem is frozen (eval-mode BN, no gradient); layer1 trains
    let c = tiny_frozen(0, Some(2)).unwrap();
    assert_eq!(stem_and_layer1_modes(&c), (false, false, true, true));
    // 1: stem and layer1 frozen
    let c = tiny_frozen(1, Some(2)).unwrap();
    assert_eq!(stem_and_layer1_modes(&c), (false, false, false, false));
    // the trace says the same: the stem's BN has a gradient at -1 and none at 0
    let dir = tempfile::tempdir().unwrap();
    for (value, stem_grad) in [(-1, true), (0, false)] {
        let path = dir.path().join(format!("trace{value}.safetensors"));
        go_n3rdet::interchange::write_trace::<f64>(&tiny_frozen(value, Some(2)).unwrap(), 3, &path)
            .unwrap();
        let (arrays, _) = go_n3rdet::nn::weights::read_safetensors(&path).unwrap();
        let has = |n: &str| arrays.iter().any(|a| a.name == n);
        assert_eq!(
            has("grad.backbone.bn1.weight"),
            stem_grad,
            "frozen_stages = {value}"
        );
        assert!(
            has("grad.backbone.layer1.0.bn1.weight"),
            "frozen_stages = {value}"
        );
    }
}
