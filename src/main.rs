//! The `go-n3rdet` command line.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "go-n3rdet",
    version,
    about = "GO-N3RDet multi-view indoor 3D object detection, pure Rust on the CPU"
)]
struct Cli {
    /// Worker threads (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the thread count, the detected SIMD level and the build profile.
    Info,
}

fn main() {
    let cli = Cli::parse();
    if let Some(t) = cli.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
    {
        eprintln!("error: could not start {t} threads: {e}");
        std::process::exit(2);
    }
    match cli.cmd {
        Cmd::Info => {
            println!("go-n3rdet {}", env!("CARGO_PKG_VERSION"));
            println!("threads: {}", rayon::current_num_threads());
            println!("simd: {}", go_n3rdet::sysinfo::simd_level());
            println!("profile: {}", go_n3rdet::sysinfo::build_profile());
        }
    }
}
