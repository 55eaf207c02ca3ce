//! `go-n3rdet demo` end to end on `tiny`: the rooms, the timed calibration of the loop, training, the held-out
//! evaluation and the report, whose planned and trained steps agree.

use go_n3rdet::demo::{CALIBRATION_STEPS, DemoOptions, run};

#[test]
fn the_demo_writes_its_report_with_planned_and_trained_steps() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = DemoOptions {
        out: tmp.path().join("demo"),
        minutes: 10.0,
        config: "tiny".into(),
        scenes: 3,
        views: 8,
        seed: 1,
        steps: Some(5),
    };
    let s = run(&opts, &mut |_| {}).unwrap();
    assert_eq!((s.steps, s.planned_steps), (5, 5));
    assert!((0.0..=1.0).contains(&s.map[0]) && s.map[1] <= s.map[0]);
    let report = std::fs::read_to_string(&s.report).unwrap();
    assert!(
        report.contains("Planned 5 steps from ")
            && report.contains(&format!(
                "over {CALIBRATION_STEPS} steps of the training loop"
            )),
        "{report}"
    );
    assert!(report.contains("trained 5 at"), "{report}");
    // the calibration run is thrown away; the run, the metrics and the pictures stay
    assert!(!opts.out.join("calibration").exists());
    for f in [
        "metrics.txt",
        "metrics.json",
        "predictions.json",
        "run/config.toml",
    ] {
        assert!(opts.out.join(f).is_file(), "{f}");
    }
    let log = std::fs::read_to_string(opts.out.join("run/log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 5);
}
