//! The scene preview shown in the README is regenerated and compared byte for byte with the golden PNG in
//! `fixtures/`. After an intended change to the generator or the preview, re-bless it with
//! `GO_N3RDET_BLESS=1 cargo test --release --test preview_golden`.

use go_n3rdet::data::synth::one_scene;

#[test]
fn preview_matches_the_golden_png() {
    let dir = tempfile::tempdir().unwrap();
    let s = one_scene(dir.path(), 12, 160, 120, 0).unwrap();
    let png = go_n3rdet::data::io::encode_png(
        &go_n3rdet::viz::preview::scene_preview(&s, 6).unwrap().img,
    );
    let golden =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/preview_scene0000_00.png");
    if std::env::var("GO_N3RDET_BLESS").is_ok() {
        std::fs::write(&golden, &png).unwrap();
    }
    let want =
        std::fs::read(&golden).expect("golden preview missing: run with GO_N3RDET_BLESS=1 once");
    assert!(
        png == want,
        "preview differs from {} (re-bless if the change is intended)",
        golden.display()
    );
}
