//! The `changedet` command line: `serve` runs the server, `sim` renders
//! simulated data sets, `preprocess` runs stages 0–2 over one for training,
//! `eval` scores a running server on one.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use changedet::config::Config;
use changedet::startup::Application;

#[derive(Parser)]
#[command(name = "changedet", version, about = "Small object change detection for indoor robots")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Serve HTTP and gRPC (the default).
    Serve {
        /// TOML file overriding the embedded defaults.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Render simulated sites with reference and live runs and exact ground truth.
    Sim(changedet::sim::SimArgs),
    /// Run pairing, warping and attention over a simulator data set for training.
    Preprocess(changedet::preprocess::PreprocessArgs),
    /// Score detection against a data set's ground truth through a running server.
    Eval(changedet::eval::EvalArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command.unwrap_or(Command::Serve { config: None }) {
        Command::Serve { config } => serve(config),
        Command::Sim(args) => changedet::sim::run(&args),
        Command::Preprocess(args) => changedet::preprocess::run(&args),
        Command::Eval(args) => changedet::eval::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("changedet: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn serve(config_file: Option<PathBuf>) -> anyhow::Result<()> {
    let config = Config::load(config_file.as_deref())?;
    changedet::telemetry::init_tracing(&config.log);
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let app = Application::build(config).await?;
        app.run(changedet::shutdown::signal()).await
    })
}
