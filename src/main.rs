//! `pilcod`: parse the command line and hand over to the library.

use clap::Parser;
use pilcod::config::{Cli, Command};
use pilcod::startup::{Application, init_tracing, run_workers, stop_on_signals};
use tokio_util::sync::CancellationToken;

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(config) => {
            init_tracing(config.log_format);
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let app = Application::build(config).await?;
                let stop = CancellationToken::new();
                stop_on_signals(stop.clone());
                app.run_until_stopped(stop).await
            })?;
            // Job threads still computing are not waited for.
            rt.shutdown_background();
            Ok(())
        }
        Command::Worker(config) => {
            init_tracing(config.log_format);
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let stop = CancellationToken::new();
                stop_on_signals(stop.clone());
                run_workers(config, stop).await
            })?;
            rt.shutdown_background();
            Ok(())
        }
        Command::Experiment(args) => {
            let args = match pilcod::experiment::ExperimentArgs::parse_cli(&args.args) {
                Ok(a) => a,
                Err(e) => {
                    // clap's own help/usage text, with its exit code.
                    if let Some(c) = e.downcast_ref::<clap::Error>() {
                        c.exit();
                    }
                    return Err(e);
                }
            };
            pilcod::experiment::run(args)
        }
        Command::Study(args) => pilcod::study::run(args),
        Command::Openapi => {
            print!("{}", pilcod::http::openapi::openapi_json());
            Ok(())
        }
    }
}
