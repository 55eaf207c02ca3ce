//! `go-n3rdet ablate`: the rows' switches, equal initialisation across rows, and a test-sized ablation end to
//! end (table structure, statistics, chart) that resumes without retraining and continues an interrupted run.

use go_n3rdet::ablate::{AblateEvent, AblateOptions, mean_std, row_config, run};
use go_n3rdet::config::{Config, Fusion, PeomEncoding, PeomPool, RenderFrom, Sampler};
use go_n3rdet::model::Detector;

#[test]
fn rows_switch_what_their_names_say() {
    let base = Config::load("small").unwrap();
    let naive = row_config(&base, "naive").unwrap();
    assert_eq!(naive.volume.fusion, Fusion::Mean);
    assert!(naive.nerf.is_none());
    let det = row_config(&base, "nerf-det").unwrap();
    assert_eq!(det.volume.fusion, Fusion::Mean);
    let n = det.nerf.unwrap();
    assert_eq!((n.sampler, n.oom), (Sampler::Uniform, false));
    let full = row_config(&base, "full").unwrap();
    let n = full.nerf.as_ref().unwrap();
    assert_eq!(full.volume.fusion, Fusion::Peom);
    assert_eq!(
        (n.sampler, n.oom, n.opacity_scaling),
        (Sampler::Dis, true, true)
    );
    assert!(
        !row_config(&base, "full-no-opacity")
            .unwrap()
            .nerf
            .unwrap()
            .opacity_scaling
    );
    assert!(
        row_config(&base, "full-detach")
            .unwrap()
            .nerf
            .unwrap()
            .detach_features
    );
    assert_eq!(
        row_config(&base, "peom-mean-pool")
            .unwrap()
            .volume
            .peom_pool,
        PeomPool::Mean
    );
    assert_eq!(
        row_config(&base, "peom-relative")
            .unwrap()
            .volume
            .peom_encoding,
        PeomEncoding::Relative
    );
    assert_eq!(
        row_config(&base, "peom-no-encoder")
            .unwrap()
            .volume
            .peom_encoding,
        PeomEncoding::Off
    );
    assert!(
        !row_config(&base, "peom-zero-offsets")
            .unwrap()
            .volume
            .peom_offsets
    );
    // Table 5 keeps the rendered samples per ray at small's 24 + 24 = 48
    let s = |row: &str| {
        let n = row_config(&base, row).unwrap().nerf.unwrap();
        (n.sampler, n.render_from, n.n_uniform, n.n_importance)
    };
    assert_eq!(s("t5-uniform").0, Sampler::Uniform);
    assert_eq!(s("t5-uniform").2, 48);
    assert_eq!(s("t5-uniform-2x").2, 96);
    assert_eq!(
        s("t5-importance"),
        (Sampler::Dis, RenderFrom::Importance, 48, 48)
    );
    assert_eq!(
        s("t5-importance-2x"),
        (Sampler::Dis, RenderFrom::Importance, 96, 96)
    );
    assert_eq!(s("t5-union"), (Sampler::Dis, RenderFrom::Union, 24, 24));
    let err = row_config(&base, "nope").unwrap_err().to_string();
    assert!(
        err.contains("unknown row 'nope'") && err.contains("peom-dis"),
        "{err}"
    );
    let plain = Config::load("imvoxelnet-r50").unwrap();
    let err = row_config(&plain, "full").unwrap_err().to_string();
    assert!(err.contains("no [nerf] section"), "{err}");
}

#[test]
fn rows_start_from_the_same_detection_weights() {
    let base = Config::load("tiny").unwrap();
    let (_, naive) = Detector::new::<f32>(&row_config(&base, "naive").unwrap(), 7);
    let (_, full) = Detector::new::<f32>(&row_config(&base, "full").unwrap(), 7);
    let mut shared = 0;
    for e in naive.entries() {
        assert_eq!(full.get(&e.name).to_vec(), e.value.to_vec(), "{}", e.name);
        shared += 1;
    }
    assert!(shared > 50);
    assert!(
        full.entries()
            .iter()
            .any(|e| e.name.starts_with("volume.peom."))
    );
}

#[test]
fn mean_std_is_the_sample_statistic() {
    let [m, s] = mean_std(&[0.2, 0.4, 0.9]);
    assert!((m - 0.5).abs() < 1e-12);
    assert!((s - (0.13f64).sqrt()).abs() < 1e-12); // ((0.09 + 0.01 + 0.16) / 2)
    assert_eq!(mean_std(&[0.3]), [0.3, 0.0]);
}

fn run_counting(opts: &AblateOptions) -> (usize, Vec<u64>) {
    let mut runs = 0;
    let mut starts = Vec::new();
    run(opts, &mut |e| match e {
        AblateEvent::Run { .. } => runs += 1,
        AblateEvent::Train(go_n3rdet::train::trainer::Event::Start(done, _)) => starts.push(done),
        _ => {}
    })
    .unwrap();
    (runs, starts)
}

#[test]
fn a_test_sized_ablation_writes_its_table_and_resumes_without_retraining() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t");
    let opts = AblateOptions {
        out: out.clone(),
        rows: vec!["naive".into(), "full".into()],
        seeds: 2,
        steps: 30,
        scenes: 8,
        views: 12,
        base: "tiny".into(),
        data_seed: 0,
        pretrain_steps: 0,
    };
    let (runs, starts) = run_counting(&opts);
    assert_eq!(runs, 4);
    assert_eq!(starts, vec![0; 4]);
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert!(table["held_out_rooms"].as_u64().unwrap() >= 1);
    assert!(table["held_out_boxes"].as_u64().unwrap() >= 1);
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["row"], "naive");
    assert_eq!(rows[1]["row"], "full");
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    for r in rows {
        let seeds: Vec<f64> = r["seeds_map25"].as_array().unwrap().iter().map(f).collect();
        assert_eq!(seeds.len(), 2);
        assert!(seeds.iter().all(|m| (0.0..=1.0).contains(m)));
        let [m, s] = mean_std(&seeds);
        assert!((f(&r["map25"][0]) - m).abs() < 1e-12 && (f(&r["map25"][1]) - s).abs() < 1e-12);
        assert!(f(&r["seconds_per_step"]) > 0.0);
    }
    assert_eq!(f(&rows[0]["delta"][0]), 0.0);
    let d = f(&rows[1]["map50"][0]) - f(&rows[0]["map50"][0]);
    assert!((f(&rows[1]["delta"][1]) - d).abs() < 1e-12);
    // PSNR and the offset statistics only where the row has a NeRF branch / PEOM
    assert!(
        rows[0]["psnr"].is_null() && rows[0]["offsets"].is_null() && rows[0]["opacity"].is_null()
    );
    let op = rows[1]["opacity"].as_array().unwrap();
    assert!(f(&op[0]) > 0.0 && f(&op[0]) < 1.0 && (0.0..=1.0).contains(&f(&op[1])));
    assert!(f(&rows[1]["psnr"]) > 0.0);
    let off = rows[1]["offsets"].as_array().unwrap();
    assert!(f(&off[0]) >= 0.0 && f(&off[1]) <= f(&off[2]) && f(&off[2]) <= 5.0);
    let runs_json = table["runs"].as_array().unwrap();
    assert_eq!(runs_json.len(), 4);
    assert!(runs_json.iter().all(|r| r["steps"] == 30));
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(
        md.contains("| naive |")
            && md.contains("| full |")
            && md.contains("go-n3rdet ablate --out")
    );
    let png = image::open(out.join("ablation.png")).unwrap();
    assert!(png.width() >= 400 && png.height() >= 300);
    for run_dir in ["naive/seed0", "naive/seed1", "full/seed0", "full/seed1"] {
        assert!(out.join("runs").join(run_dir).join("result.json").is_file());
    }

    // again: nothing is retrained and the table is the same
    let (runs, starts) = run_counting(&opts);
    assert_eq!((runs, starts.len()), (0, 0));
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(again["rows"], table["rows"]);

    // an interrupted run (no result, its newest checkpoint gone) continues from the one before, and ends where
    // the uninterrupted run ended (resume is bit-identical)
    let run_dir = out.join("runs/full/seed1");
    let ckpts = go_n3rdet::train::checkpoint::list(&run_dir.join("checkpoints"));
    assert!(ckpts.len() >= 2, "needs an earlier checkpoint");
    std::fs::remove_file(&ckpts.last().unwrap().1).unwrap();
    std::fs::remove_file(run_dir.join("result.json")).unwrap();
    let (runs, starts) = run_counting(&opts);
    assert_eq!(runs, 1);
    assert_eq!(starts.len(), 1);
    assert!(
        starts[0] > 0 && starts[0] < 30,
        "resumed at step {}",
        starts[0]
    );
    let resumed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(
        resumed["rows"][1]["seeds_map25"],
        table["rows"][1]["seeds_map25"]
    );
    assert_eq!(
        resumed["rows"][1]["seeds_map50"],
        table["rows"][1]["seeds_map50"]
    );

    // other data options in the same folder are refused
    let other = AblateOptions { scenes: 9, ..opts };
    let err = run(&other, &mut |_| {}).unwrap_err().to_string();
    assert!(
        err.contains("ablate.json") && err.contains("--out"),
        "{err}"
    );
}
