//! `evsbox-hwtest`: hardware-in-loop checks. Wires arguments to the library.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use evsbox_hwtest::args::{DeviceArgs, FaultArgs};
use evsbox_hwtest::simulation::{self, SimulationConfig};
use evsbox_hwtest::{plot, report};

#[derive(Parser)]
#[command(
    name = "evsbox-hwtest",
    version,
    about = "Hardware-in-loop checks of the evsbox sensing box"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// RGB VSync → EXT_TRIGGER timing: latency, jitter, missing/double edges, pairing.
    TriggerTiming {
        /// Measure the real box's cameras.
        #[arg(long, conflicts_with = "simulate")]
        device: bool,
        /// Run the simulated camera pair through the same pairing code.
        #[arg(long)]
        simulate: bool,
        /// Minutes to measure (simulated minutes take seconds).
        #[arg(long, default_value_t = 1.0)]
        minutes: f64,
        /// Write the JSON report here.
        #[arg(long)]
        json: PathBuf,
        /// Write a PNG plot of jitter over time here.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Simulated latency jitter (σ), µs.
        #[arg(long, default_value_t = 2.0)]
        jitter_us: f64,
        #[command(flatten)]
        faults: FaultArgs,
        /// Simulated late start of the event camera, s.
        #[arg(long, default_value_t = 0.0)]
        late_start_s: f64,
        /// Random seed of the simulation.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Busy threads that load the CPU during the run (0 = none).
        #[arg(long, default_value_t = 0)]
        cpu_load: usize,
        #[command(flatten)]
        rgb: DeviceArgs,
    },
}

fn main() -> anyhow::Result<()> {
    let Command::TriggerTiming {
        device,
        simulate,
        minutes,
        json,
        plot,
        jitter_us,
        faults,
        late_start_s,
        seed,
        cpu_load,
        rgb,
    } = Cli::parse().command;
    if device == simulate {
        bail!("give exactly one of --device (the real box) and --simulate");
    }
    if minutes <= 0.0 {
        bail!("--minutes must be positive");
    }
    let stop = Arc::new(AtomicBool::new(false));
    let load: Vec<_> = (0..cpu_load)
        .map(|_| {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                let mut x = 1u64;
                while !stop.load(Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    std::hint::black_box(x);
                }
            })
        })
        .collect();
    let measurement = if device {
        let result =
            evsbox_hwtest::device::run(minutes, rgb.camera(), rgb.fps, rgb.expected_latency_us);
        if result.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        result?
    } else {
        simulation::run(&SimulationConfig {
            minutes,
            jitter_us,
            drift_ppm: faults.drift_ppm,
            drop_rate: faults.drop_rate,
            double_rate: faults.double_rate,
            late_start_s,
            seed,
            ..SimulationConfig::default()
        })
    };
    stop.store(true, Ordering::Relaxed);
    for t in load {
        let _ = t.join();
    }
    let report = report::build(
        &measurement,
        if device { "device" } else { "simulate" },
        minutes,
        cpu_load,
    );
    std::fs::write(&json, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    if let Some(plot_path) = plot {
        plot::write_jitter_plot(&plot_path, &measurement.timings, report.jitter_us.p99)?;
    }
    println!(
        "{} frames, {} paired, {} unmatched ({} missing edges), {} double edges; latency p50 {:.1} µs p99 {:.1} µs; jitter p99 {:.1} µs; drift {:.2} ppm",
        report.frames, report.paired, report.unmatched_frames, report.missing_edges, report.double_edges,
        report.latency_us.p50, report.latency_us.p99, report.jitter_us.p99, report.clock_drift_ppm
    );
    Ok(())
}
