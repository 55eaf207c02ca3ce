//! The processes of a training run and the two ways they exchange data (docs/distributed.md). Both primitives
//! only move bytes; every sum over scenes is done by [`crate::train::batch`] in one fixed order, so a run's result
//! does not depend on how many processes share its batch.

use crate::error::{Error, Result};

/// The processes of a run: one ([`Single`]), or the ranks of an MPI job (`train::mpi`, cargo feature `mpi`).
pub trait Collective {
    /// This process's rank, 0-based.
    fn rank(&self) -> usize;
    /// Number of processes.
    fn size(&self) -> usize;
    /// Every rank's bytes, in rank order (a copy, no arithmetic).
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>>;
    /// `to[j]` goes to rank j; returns what every rank sent to this one, in rank order.
    fn all_to_all(&self, to: Vec<Vec<u8>>) -> Vec<Vec<u8>>;
    /// Ends every process of the run with `code` after this one failed (a lone exit could leave the others
    /// waiting in an exchange).
    fn abort(&self, code: i32) -> !;
    /// What the run is, for messages ("1 process", "MPI rank 1 of 4").
    fn describe(&self) -> String;
    /// Rank 0 writes the run's files; the others only compute.
    fn is_root(&self) -> bool {
        self.rank() == 0
    }
    /// Bytes this process has sent to others and seconds it has spent in exchanges (waiting for the others
    /// included), since it started; zero for one process.
    fn traffic(&self) -> Traffic {
        Traffic::default()
    }
}

/// What a process has exchanged: bytes sent to other processes and seconds spent in exchanges.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Traffic {
    /// Bytes sent to other ranks (a rank's own part not counted).
    pub bytes: u64,
    /// Seconds inside exchange calls.
    pub seconds: f64,
}

impl Traffic {
    /// What was exchanged between `earlier` and `self`.
    pub fn since(self, earlier: Traffic) -> Traffic {
        Traffic {
            bytes: self.bytes - earlier.bytes,
            seconds: self.seconds - earlier.seconds,
        }
    }
}

/// One process: the exchanges return their input.
#[derive(Clone, Copy, Debug, Default)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        vec![mine.to_vec()]
    }
    fn all_to_all(&self, to: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
        to
    }
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
    fn describe(&self) -> String {
        "1 process".into()
    }
}

/// Waits until every rank has come here.
pub fn barrier(comm: &dyn Collective) {
    if comm.size() > 1 {
        comm.all_gather(&[]);
    }
}

/// Checks that every rank holds the same `value` of `what` (a config hash, a data fingerprint, a weights hash):
/// the error names rank 0 and the first rank that differs, with both values. Every rank gets the same answer,
/// so they stop together.
pub fn agree(comm: &dyn Collective, what: &str, value: &str) -> Result<()> {
    let all = comm.all_gather(value.as_bytes());
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    match all.iter().position(|v| v != &all[0]) {
        None => Ok(()),
        Some(r) => Err(Error::msg(format!(
            "the ranks disagree on the {what}: rank 0 has {}, rank {r} has {}; every rank must run the same \
             command on the same data",
            text(&all[0]),
            text(&all[r])
        ))),
    }
}

/// FNV-1a, 64 bit: the fingerprints that [`agree`] compares.
pub fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u64 {
    bytes.into_iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}
