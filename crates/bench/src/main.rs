//! The `visage-bench` binary: the tables of `docs/performance.md`, and the
//! derivation of the shipped expression model.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "visage-bench",
    about = "visage's benchmark tables (speed, memory, fidelity, tracking, detection, HTTP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Procedural face sizes (approximate vertex counts).
    #[arg(long, value_delimiter = ',', default_value = "5000,13000,50000,200000")]
    sizes: Vec<usize>,
    /// Also run the HTTP load benchmark (frames per second, 2 clients, binary output).
    #[arg(long)]
    http: bool,
    /// Run only the HTTP load benchmark.
    #[arg(long)]
    http_only: bool,
    /// Run only the realism tables (landmarks, head pose, the real clip, smoothing).
    #[arg(long)]
    realism_only: bool,
    /// Run only the speed table (the ICT face's solves per frame, ms per
    /// frame in the engine and over HTTP, and the NumPy + CHOLMOD
    /// reference when VISAGE_REFERENCE_PYTHON is set)
    #[arg(long)]
    speed_only: bool,
    /// Folder of the shared data (ICT-FaceKit, MediaPipe, the Megamind clip) for the realism tables.
    #[arg(long, default_value = "../shared/data")]
    data: std::path::PathBuf,
    /// Mesh files (OBJ, GLB, glTF, JSON) to add to the table.
    files: Vec<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Derive the expression model (`assets/ict-facekit/expression_model.json`) from
    /// ICT-FaceKit's development expressions in the shared data.
    ExpressionModel {
        /// Folder of the shared data (ICT-FaceKit).
        #[arg(long, default_value = "../shared/data")]
        data: std::path::PathBuf,
        /// Where to write the model.
        #[arg(long, default_value = "assets/ict-facekit/expression_model.json")]
        out: std::path::PathBuf,
    },
}

fn main() {
    let cli = Cli::parse();
    if let Some(Command::ExpressionModel { data, out }) = &cli.command {
        match visage_bench::expression_model::run(data, out) {
            Ok(report) => print!("{report}"),
            Err(e) => {
                eprintln!("visage-bench expression-model: {e}");
                std::process::exit(1);
            }
        }
        return;
    }
    if cli.speed_only {
        print!("{}", visage_bench::speed_table());
        return;
    }
    if !cli.http_only && !cli.realism_only {
        print!("{}", visage_bench::run(&cli.files, &cli.sizes));
    }
    if !cli.http_only {
        print!("{}", visage_bench::realism::run(&cli.data));
    }
    if cli.http || cli.http_only {
        match visage_bench::http_load(2, 1500) {
            Ok(s) => print!("{s}"),
            Err(e) => eprintln!("http bench failed: {e}"),
        }
    }
}
