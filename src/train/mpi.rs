//! The ranks of an MPI job as a [`Collective`] (cargo feature `mpi`; docs/distributed.md): the `mpi` crate
//! over the system's MPI library. Only data movement is asked of MPI (Allgatherv and Alltoallv of bytes), never a
//! reduction, because MPI does not promise an order of summation.

use mpi::Count;
use mpi::datatype::{Partition, PartitionMut};
use mpi::environment::{Threading, Universe};
use mpi::topology::SimpleCommunicator;
use mpi::traits::{Communicator, CommunicatorCollectives};

use std::cell::Cell;
use std::time::Instant;

use super::collective::{Collective, Traffic};
use crate::error::{Error, Result};

/// Environment variables that MPI launchers set in every process they start (Open MPI's `mpirun`, and Slurm's
/// `srun` with PMI-2 or PMIx).
const LAUNCHER_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"];

/// True when this process was started by an MPI launcher.
pub fn launched_by_mpi() -> bool {
    LAUNCHER_VARS.iter().any(|v| std::env::var_os(v).is_some())
}

/// The MPI library this binary runs on (`MPI_Get_library_version`, first line).
pub fn library() -> String {
    mpi::environment::library_version()
        .ok()
        // the C string's terminator may come along
        .and_then(|v| {
            v.lines().next().map(|l| {
                l.trim_matches(|c: char| c == '\0' || c.is_whitespace())
                    .to_string()
            })
        })
        .unwrap_or_else(|| "unknown MPI library".into())
}

/// `MPI_COMM_WORLD`, initialised for a process whose MPI calls all come from the main thread.
pub struct MpiWorld {
    world: SimpleCommunicator,
    traffic: Cell<Traffic>,
    _universe: Universe,
}

impl MpiWorld {
    /// Initialises MPI.
    pub fn init() -> Result<Self> {
        let (universe, _) = mpi::initialize_with_threading(Threading::Funneled)
            .ok_or_else(|| Error::msg("MPI is already initialised in this process"))?;
        Ok(Self {
            world: universe.world(),
            traffic: Cell::new(Traffic::default()),
            _universe: universe,
        })
    }

    /// Runs one exchange that sends `bytes` to other ranks, adding it and its time to the traffic.
    fn counted<R>(&self, bytes: usize, f: impl FnOnce() -> R) -> R {
        let t = Instant::now();
        let r = f();
        let mut tr = self.traffic.get();
        tr.bytes += bytes as u64;
        tr.seconds += t.elapsed().as_secs_f64();
        self.traffic.set(tr);
        r
    }
}

fn counts(lens: impl Iterator<Item = usize>) -> (Vec<Count>, Vec<Count>) {
    let counts: Vec<Count> = lens
        .map(|n| Count::try_from(n).expect("an MPI message over 2 GiB"))
        .collect();
    let displs = counts
        .iter()
        .scan(0 as Count, |acc, &c| {
            let d = *acc;
            *acc = acc.checked_add(c).expect("an MPI exchange over 2 GiB");
            Some(d)
        })
        .collect();
    (counts, displs)
}

fn split(buf: &[u8], counts: &[Count], displs: &[Count]) -> Vec<Vec<u8>> {
    counts
        .iter()
        .zip(displs)
        .map(|(&c, &d)| buf[d as usize..(d + c) as usize].to_vec())
        .collect()
}

impl Collective for MpiWorld {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        self.world.size() as usize
    }
    fn all_gather(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        let n = self.size();
        self.counted((n - 1) * mine.len(), || self.gather_bytes(mine))
    }
    fn all_to_all(&self, to: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
        let r = self.rank();
        let sent = to
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != r)
            .map(|(_, v)| v.len())
            .sum();
        self.counted(sent, || self.exchange_bytes(to))
    }
    fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }
    fn describe(&self) -> String {
        format!("MPI rank {} of {}", self.rank(), self.size())
    }
    fn traffic(&self) -> Traffic {
        self.traffic.get()
    }
}

impl MpiWorld {
    fn gather_bytes(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        let n = self.size();
        let mut lens = vec![0 as Count; n];
        let len = Count::try_from(mine.len()).expect("an MPI message over 2 GiB");
        self.world.all_gather_into(&len, &mut lens[..]);
        let (counts, displs) = counts(lens.iter().map(|&c| c as usize));
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        // never empty: Open MPI refuses a receive buffer at the address of an empty send buffer
        let mut buf = vec![0u8; total.max(1)];
        {
            let mut part = PartitionMut::new(&mut buf[..], &counts[..], &displs[..]);
            self.world.all_gather_varcount_into(mine, &mut part);
        }
        split(&buf, &counts, &displs)
    }
    fn exchange_bytes(&self, to: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
        let (send_counts, send_displs) = counts(to.iter().map(Vec::len));
        let mut recv_counts = vec![0 as Count; self.size()];
        self.world
            .all_to_all_into(&send_counts[..], &mut recv_counts[..]);
        let (recv_counts, recv_displs) = counts(recv_counts.iter().map(|&c| c as usize));
        let send: Vec<u8> = to.concat();
        let total: usize = recv_counts.iter().map(|&c| c as usize).sum();
        // never empty: Open MPI refuses a receive buffer at the address of an empty send buffer
        let mut buf = vec![0u8; total.max(1)];
        {
            let part = Partition::new(&send[..], &send_counts[..], &send_displs[..]);
            let mut rpart = PartitionMut::new(&mut buf[..], &recv_counts[..], &recv_displs[..]);
            self.world.all_to_all_varcount_into(&part, &mut rpart);
        }
        split(&buf, &recv_counts, &recv_displs)
    }
}
