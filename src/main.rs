//! The `visage` binary: `visage [serve]`, `visage key`, `visage demo`.
//! The bench is its own binary, `visage-bench` (crates/bench).

mod demo;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "visage",
    version,
    about = "Facial animation transfer from 2D video onto 3D face meshes"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    config: visage::service::Config,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (the default).
    Serve,
    /// Make a new random API key and print its line for the keys file
    /// (`VISAGE_API_KEYS_FILE`): the key itself is printed once and stored nowhere.
    Key {
        /// The tenant the key belongs to.
        #[arg(long)]
        tenant: String,
        /// `user` (its own sessions) or `admin` (also lists every session and reads /metrics).
        #[arg(long, default_value = "user")]
        role: String,
    },
    /// Run the whole pipeline offline on the built-in sample clip: render, track, transfer, write outputs.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "visage-demo")]
        out: std::path::PathBuf,
        /// Which sample face: `face` (the ICT-FaceKit face) or `procedural`.
        #[arg(long, default_value = "face")]
        sample: String,
        /// Vertex count of the procedural face.
        #[arg(long, default_value_t = 13_000)]
        vertices: usize,
        /// Head motion in the clip: `none` or `head`.
        #[arg(long, default_value = "none")]
        motion: String,
        /// A folder of real frames (PNG or JPEG, in name order) to run through a detection track
        /// instead of the sample clip.
        #[arg(long)]
        video: Option<std::path::PathBuf>,
    },
}

/// The demo's face and head motion from the command line.
fn demo_face(
    sample: &str,
    vertices: usize,
    motion: &str,
) -> Result<
    (
        std::sync::Arc<visage::samples::SampleFace>,
        visage::samples::ClipMotion,
    ),
    String,
> {
    use visage::samples::{ClipMotion, SampleFace, SampleKind};
    let face = match SampleKind::parse(sample) {
        Some(SampleKind::Face) => SampleFace::ict().map_err(|e| e.to_string())?,
        Some(SampleKind::Procedural) => SampleFace::procedural(vertices),
        None => return Err(format!("--sample {sample}: use 'face' or 'procedural'")),
    };
    let motion = match motion {
        "none" => ClipMotion::None,
        "head" => ClipMotion::Head,
        other => return Err(format!("--motion {other}: use 'none' or 'head'")),
    };
    Ok((std::sync::Arc::new(face), motion))
}

fn main() {
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Key { tenant, role }) => match visage::service::auth::new_key(&tenant, &role)
        {
            Ok((key, line)) => {
                eprintln!("# the key, for the client's Authorization: Bearer header (shown once):");
                println!("{key}");
                eprintln!(
                    "# its line for the keys file (append quotas such as sessions=100 fps=60):"
                );
                println!("{line}");
            }
            Err(e) => {
                eprintln!("visage key: {e}");
                std::process::exit(2);
            }
        },
        Some(Command::Demo {
            out,
            sample,
            vertices,
            motion,
            video,
        }) => match demo_face(&sample, vertices, &motion).and_then(|(face, motion)| match &video {
            Some(dir) => demo::run_video(&out, dir, face),
            None => demo::run(&out, face, motion),
        }) {
            Ok(report) => print!("{report}"),
            Err(e) => {
                eprintln!("visage demo: {e}");
                std::process::exit(1);
            }
        },
        Some(Command::Serve) | None => {
            tracing_subscriber::fmt()
                .with_env_filter(
                    tracing_subscriber::EnvFilter::try_from_default_env()
                        .unwrap_or_else(|_| "info,tower_http=warn".into()),
                )
                .init();
            let rt = match tokio::runtime::Runtime::new() {
                Ok(rt) => rt,
                Err(e) => {
                    eprintln!("cannot start the runtime: {e}");
                    std::process::exit(1);
                }
            };
            let result = rt.block_on(visage::service::serve(cli.config));
            // blocking jobs still running are abandoned, not waited for
            rt.shutdown_timeout(std::time::Duration::from_secs(1));
            if let Err(e) = result {
                eprintln!("visage: {e}");
                std::process::exit(1);
            }
        }
    }
}
