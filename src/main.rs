//! The `planecal` binary: one build, every role as a subcommand.

use clap::{Parser, Subcommand};
use planecal::cli;
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(
    name = "planecal",
    version,
    about = "LiDAR–camera extrinsic calibration from a hand-held checkerboard"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Decode a recording or an image and print what planecal sees in it, as JSON.
    #[command(subcommand)]
    Inspect(Inspect),
    /// Benchmarks, runnable on the target computer.
    #[command(subcommand)]
    Bench(Bench),
    /// Write extrinsic.json in another tool's format (ros, autoware, opencv, kalibr).
    Export(cli::export::Args),
    /// Solve the extrinsic from a recording in one process; writes <out>/extrinsic.json.
    Calibrate(cli::calibrate::Args),
    /// Write a synthetic recording (and its truth, outside the recording).
    Simulate(cli::simulate::Args),
    /// The daemon's progress for the technician: σ per axis, poses, the next pose to show.
    Status(cli::status::Args),
    /// LiDAR points drawn on a camera frame through a result, beside a coverage plot (PNG).
    Overlay(cli::overlay::Args),
    /// Capture a recording from the live sensors of the configuration.
    Record(cli::record::Args),
    /// The four processes on a recording; writes <out>/extrinsic.json (exit status as calibrate).
    Replay(cli::replay::Args),
    /// Simulate a recording, replay it through the four processes, print the error against truth.
    Demo(cli::demo::Args),
    /// The daemon on live sensors: the four processes from the configuration, supervised;
    /// `--boot-check` tests the stored calibration.
    Run(cli::run::Args),
    /// The camera driver process (started by run and replay).
    Camera(cli::camera::Args),
    /// The LiDAR driver process (started by run and replay).
    Lidar(cli::lidar::Args),
    /// The detector process (started by run and replay).
    Detector(cli::detector::Args),
    /// The solver process (started by run and replay).
    Solver(cli::solver::Args),
}

#[derive(Debug, Subcommand)]
enum Inspect {
    /// One JSON object per LiDAR frame of a capture.
    Lidar(cli::inspect_lidar::Args),
    /// Find the checkerboard in one image and print its corners and pose.
    Board(cli::inspect_board::Args),
    /// The LiDAR board extractor on every frame of a capture: one JSON object per frame.
    Scan(cli::inspect_scan::Args),
}

#[derive(Debug, Subcommand)]
enum Bench {
    /// Decoding throughput: capture → scan → xyz.
    Lidar(cli::bench_lidar::Args),
    /// Checkerboard detection: ms per image, corner error, against OpenCV.
    Board(cli::bench_board::Args),
    /// Lens models (project, Jacobian, unproject) and the board pose.
    Camera(cli::bench_camera::Args),
    /// LiDAR board extraction: ms per scan on one core.
    Extract(cli::bench_extract::Args),
    /// Estimator accuracy on simulated scenes: error, bound, ratio, reported σ, solve time.
    Accuracy(cli::bench_accuracy::Args),
    /// The four processes on a 1280×800 @ 30 fps + 128×1024 @ 10 Hz recording at the recorded
    /// pace: CPU per process, end-to-end latency, the IPC hop of a 6 MB frame against a memcpy.
    Pipeline(cli::bench_pipeline::Args),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("PLANECAL_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Inspect(Inspect::Lidar(a)) => cli::inspect_lidar::run(a),
        Command::Inspect(Inspect::Board(a)) => cli::inspect_board::run(a),
        Command::Inspect(Inspect::Scan(a)) => cli::inspect_scan::run(a),
        Command::Bench(Bench::Lidar(a)) => cli::bench_lidar::run(a),
        Command::Bench(Bench::Board(a)) => cli::bench_board::run(a),
        Command::Bench(Bench::Camera(a)) => cli::bench_camera::run(a),
        Command::Bench(Bench::Extract(a)) => cli::bench_extract::run(a),
        Command::Export(a) => cli::export::run(a),
        Command::Simulate(a) => cli::simulate::run(a),
        Command::Bench(Bench::Accuracy(a)) => cli::bench_accuracy::run(a),
        Command::Bench(Bench::Pipeline(a)) => cli::bench_pipeline::run(a),
        Command::Overlay(a) => cli::overlay::run(a),
        Command::Record(a) => cli::record::run(a),
        // Its own exit codes: 2 for coverage not reached, 1 for input errors.
        Command::Calibrate(a) => return cli::calibrate::main(a),
        // Its own exit code for "no daemon running".
        Command::Status(a) => return cli::status::main(a),
        Command::Replay(a) => return cli::replay::main(a),
        Command::Run(a) => return cli::run::main(a),
        Command::Solver(a) => return cli::solver::main(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::Camera(a) => cli::camera::run(a),
        Command::Lidar(a) => cli::lidar::run(a),
        Command::Detector(a) => cli::detector::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the chain of contexts, outermost first.
            eprintln!("planecal: {e:#}");
            ExitCode::FAILURE
        }
    }
}
