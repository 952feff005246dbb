//! `harl-train`: offline RL on labelled logs. Parses flags, calls the library, maps
//! errors to exit statuses (0 ok, 2 usage, 3 bad input).

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use harl_train::dataset::{DatasetOptions, DatasetReader};

#[derive(Parser)]
#[command(
    name = "harl-train",
    version,
    about = "Offline RL on harl-labelled driving logs"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Read labelled logs as training data and count what they give: transitions,
    /// episodes by how they ended, frames skipped by reason.
    Dataset {
        /// Labelled logs (`harl label` output).
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// A gap between labelled frames longer than this ends an episode (seconds).
        #[arg(long, default_value_t = 1.0)]
        gap_s: f64,
        /// Print the counts as JSON.
        #[arg(long)]
        json: bool,
    },
}

fn dataset(data: &[PathBuf], gap_s: f64, json: bool) -> Result<(), (String, i32)> {
    if !(gap_s.is_finite() && gap_s > 0.0) {
        return Err((format!("--gap-s: expected seconds > 0, found {gap_s}"), 2));
    }
    let options = DatasetOptions {
        gap_s,
        ..DatasetOptions::default()
    };
    let mut reader = DatasetReader::new(&options);
    for path in data {
        let name = path.display().to_string();
        let file =
            std::fs::File::open(path).map_err(|e| (format!("{name}: cannot open: {e}"), 3))?;
        reader
            .read_log(std::io::BufReader::new(file), &name, &mut |_| ())
            .map_err(|e| (e.to_string(), e.exit_code()))?;
    }
    let report = reader.finish();
    if json {
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| (format!("cannot write JSON: {e}"), 1))?;
        println!("{text}");
    } else {
        let ends: Vec<String> = report
            .episodes
            .iter()
            .map(|(end, n)| {
                format!(
                    "{n} {}",
                    serde_json::to_value(end).map_or_else(
                        |_| String::new(),
                        |v| v.as_str().unwrap_or_default().to_string()
                    )
                )
            })
            .collect();
        let skipped: Vec<String> = report
            .skipped
            .iter()
            .map(|(why, n)| format!("{n} {why}"))
            .collect();
        println!(
            "harl-train: {} logs: {} transitions from {} labelled frames; {} episodes ({}){}",
            report.logs,
            report.transitions,
            report.frames,
            report.episode_count(),
            ends.join(", "),
            if skipped.is_empty() {
                String::new()
            } else {
                format!("; skipped {}", skipped.join("; "))
            }
        );
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Dataset { data, gap_s, json } => dataset(&data, gap_s, json),
    };
    if let Err((message, code)) = result {
        eprintln!("harl-train: error: {message}");
        std::process::exit(code);
    }
}
