//! `evsbox-hwtest`: hardware-in-loop checks. Wires arguments to the library.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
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
        /// Simulated RGB clock drift, ppm.
        #[arg(long, default_value_t = 0.0)]
        drift_ppm: f64,
        /// Simulated share of lost edges.
        #[arg(long, default_value_t = 0.0)]
        drop_rate: f64,
        /// Simulated share of doubled rising edges.
        #[arg(long, default_value_t = 0.0)]
        double_rate: f64,
        /// Simulated late start of the event camera, s.
        #[arg(long, default_value_t = 0.0)]
        late_start_s: f64,
        /// Random seed of the simulation.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Busy threads that load the CPU during the run (0 = none).
        #[arg(long, default_value_t = 0)]
        cpu_load: usize,
        /// RGB camera for --device: "u3v" or a V4L2 device node such as /dev/video0.
        #[arg(long, default_value = "u3v")]
        rgb: String,
        /// RGB frame rate for --device, Hz.
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// Frame host arrival minus edge host arrival for --device, µs.
        #[arg(long, default_value_t = 15_000)]
        expected_latency_us: i64,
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
        drift_ppm,
        drop_rate,
        double_rate,
        late_start_s,
        seed,
        cpu_load,
        rgb,
        fps,
        expected_latency_us,
    } = Cli::parse().command;
    if device == simulate {
        bail!("give exactly one of --device (the real box) and --simulate");
    }
    if !(0.0..=1.0).contains(&drop_rate) || !(0.0..=1.0).contains(&double_rate) || minutes <= 0.0 {
        bail!("--drop-rate and --double-rate must be within 0..=1 and --minutes positive");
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
        let camera = if rgb == "u3v" {
            evsbox_hwtest::device::RgbCamera::U3v
        } else {
            evsbox_hwtest::device::RgbCamera::V4l2(rgb.clone())
        };
        let result = evsbox_hwtest::device::run(minutes, camera, fps, expected_latency_us);
        if result.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        result?
    } else {
        simulation::run(&SimulationConfig {
            minutes,
            jitter_us,
            drift_ppm,
            drop_rate,
            double_rate,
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
