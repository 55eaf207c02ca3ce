//! What an ablation runs (`AblateOptions`, stored as `ablate.json` and checked on resume), and the data seed of
//! its pretraining rooms.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// What to run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AblateOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Row names (see [`ROWS`]), the first is the reference for the deltas.
    pub rows: Vec<String>,
    /// Seeds per row (0, 1, ...): initialisation, scene order, views and origin shifts.
    pub seeds: usize,
    /// Training steps of every run.
    pub steps: u64,
    /// Rooms to generate; the held-out split gets 20% of them.
    pub scenes: usize,
    /// Views per room.
    pub views: usize,
    /// The preset (or TOML file) every row starts from.
    pub base: String,
    /// Seed of the generated rooms.
    pub data_seed: u64,
    /// Steps of detector-only pretraining on other rooms (docs/decisions.md, "Protocols"); 0 trains every
    /// row from scratch at the base's rates. With N > 0 every row starts from that checkpoint (by name) and
    /// fine-tunes at the reference's rates.
    #[serde(default)]
    pub pretrain_steps: u64,
}

impl Default for AblateOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("ablate-out"),
            rows: ["naive", "nerf-det", "peom-dis", "full"]
                .map(String::from)
                .to_vec(),
            seeds: 3,
            steps: 700,
            scenes: 60,
            views: 40,
            base: "small".into(),
            data_seed: 0,
            pretrain_steps: 0,
        }
    }
}

/// The data seed of the pretraining rooms (docs/decisions.md, "Protocols"): derived from, and never equal to, the
/// seed of the rooms the rows are trained and evaluated on.
pub fn pretrain_data_seed(data_seed: u64) -> u64 {
    data_seed ^ 0x7072_6574_7261_696e
}
