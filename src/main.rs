//! The `visage` binary: `visage [serve]`, `visage bench`, `visage demo`.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "visage", version, about = "Facial animation transfer from 2D video onto 3D face meshes")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Print the engine benchmark table (procedural faces, then each mesh file).
    Bench {
        /// Procedural face sizes (approximate vertex counts).
        #[arg(long, value_delimiter = ',', default_value = "5000,13000,50000,200000")]
        sizes: Vec<usize>,
        /// Mesh files (OBJ, GLB, glTF, JSON) to add to the table.
        files: Vec<String>,
    },
}

fn main() {
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Bench { sizes, files }) => print!("{}", visage::bench::run(&files, &sizes)),
        None => {}
    }
}
