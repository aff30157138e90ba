//! `evsbox calibrate`: field calibration for technicians.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context as _};
use clap::{Args, Subcommand, ValueEnum};
use evsbox_cli::supervisor;
use evsbox_vision::camera::LensModel;

use super::{number_within, print_json_or, verdict, Context};

/// Where and how a calibration command writes its result.
#[derive(Args)]
pub struct CalibrationOutput {
    /// Calibration directory.
    #[arg(long, default_value = "/var/lib/evsbox/calibration")]
    out: PathBuf,
    /// Replace a calibration with a lower RMS.
    #[arg(long)]
    force: bool,
    /// Machine-readable result.
    #[arg(long)]
    json: bool,
}

impl CalibrationOutput {
    fn print(&self, result: &evsbox_cli::calibrate::IntrinsicsResult) -> anyhow::Result<()> {
        print_json_or(self.json, result, || evsbox_cli::calibrate::render(result))
    }
}

/// The lens model an RGB calibration solves for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LensArg {
    /// Brown–Conrady k1 k2 p1 p2 k3.
    Pinhole,
    /// Kannala–Brandt k1..k4 (OpenCV's cv::fisheye), for lenses wider than ~100°.
    Fisheye,
}

impl From<LensArg> for LensModel {
    fn from(lens: LensArg) -> Self {
        match lens {
            LensArg::Pinhole => LensModel::BrownConrady,
            LensArg::Fisheye => LensModel::KannalaBrandt,
        }
    }
}

/// Field calibration for technicians (writes versioned files into the calibration
/// directory).
#[derive(Subcommand)]
pub enum CalibrateCommand {
    /// Event-camera intrinsics from a RAW recording of the blinking pattern (`calibrate
    /// pattern`): blinking-pixel frames per window, chessboard corners, the same solve.
    EventIntrinsics {
        /// RAW recording (EVT 2.0/2.1/3.0) of the pattern shown at several poses.
        #[arg(long, required_unless_present = "live", conflicts_with = "live")]
        raw: Option<PathBuf>,
        /// Record the running capture daemon's events for --duration instead (kept under
        /// OUT/views/), then solve on them.
        #[arg(long)]
        live: bool,
        /// Seconds to record with --live (hold each pose for a window, then move).
        #[arg(long, default_value_t = 30.0, value_parser = number_within(2.0, 600.0, false))]
        duration: f64,
        /// The board as shown: chessboard:COLSxROWS:SQUARE_M or
        /// charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M[:DICTIONARY].
        #[arg(long)]
        board: String,
        /// One view per window of this length; hold each pose at least this long, ms.
        #[arg(long, default_value_t = 500)]
        window_ms: u64,
        #[command(flatten)]
        output: CalibrationOutput,
    },
    /// Event↔RGB extrinsics (and with --world-tags the box's pose in the world) from a
    /// recording of the blinking AprilTag page held at several places in front of the box.
    Extrinsics {
        /// A recording (evsbox record) of the blinking tag.
        #[arg(long)]
        recording: PathBuf,
        /// Side of the tag's black square, m.
        #[arg(long)]
        tag_size: f64,
        /// JSON list of tags fixed in the venue at known world poses (box↔world).
        #[arg(long)]
        world_tags: Option<PathBuf>,
        /// One view per window of this length; hold each pose at least this long, ms.
        #[arg(long, default_value_t = 500)]
        window_ms: u64,
        /// Calibration directory: the intrinsics are read from it, the extrinsics written to it.
        #[command(flatten)]
        output: CalibrationOutput,
    },
    /// The box's pose in the static map (box↔map registration) from its RGB images localized
    /// against the map; needs the event↔RGB extrinsics (calibrate extrinsics) first.
    Register {
        /// The static map (evsbox map build/import).
        #[arg(long)]
        map: PathBuf,
        /// The box's RGB images: a directory of PNG/JPEG, or a recording (evsbox record).
        #[arg(long)]
        images: PathBuf,
        /// Calibration directory: intrinsics and extrinsics are read from it and updated.
        #[command(flatten)]
        output: CalibrationOutput,
    },
    /// A short trigger/pairing check (the hwtest harness's measurement) with a pass/fail
    /// verdict in words; exit 1 on fail. Stop capture first on the box: it holds the cameras.
    SyncCheck {
        /// Measure the box's cameras.
        #[arg(
            long,
            conflicts_with = "simulate",
            required_unless_present = "simulate"
        )]
        device: bool,
        /// Rehearse on the simulated camera pair (with --drop-rate … to see a failure).
        #[arg(long)]
        simulate: bool,
        /// Length of the check, s.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[command(flatten)]
        rgb: evsbox_hwtest::args::DeviceArgs,
        #[command(flatten)]
        faults: evsbox_hwtest::args::FaultArgs,
        /// Calibration directory (sync_check.json is written there).
        #[arg(long, default_value = "/var/lib/evsbox/calibration")]
        out: PathBuf,
        /// Machine-readable result.
        #[arg(long)]
        json: bool,
    },
    /// Checks the stored RGB (--images) or event-camera (--raw) intrinsics on fresh views of
    /// the board and says whether to recalibrate (exit 1 then).
    Verify {
        /// Directory of fresh PNG/JPEG photos of the board (checks the RGB intrinsics).
        #[arg(long, required_unless_present = "raw", conflicts_with = "raw")]
        images: Option<PathBuf>,
        /// A fresh RAW recording of the blinking pattern (checks the event-camera intrinsics).
        #[arg(long)]
        raw: Option<PathBuf>,
        /// With --raw: window per blinking-pixel frame, ms.
        #[arg(long, default_value_t = 500)]
        window_ms: u64,
        /// The board: chessboard:COLSxROWS:SQUARE_M or
        /// charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M[:DICTIONARY].
        #[arg(long)]
        board: String,
        /// Calibration directory.
        #[arg(long, default_value = "/var/lib/evsbox/calibration")]
        calibration: PathBuf,
        /// Machine-readable result.
        #[arg(long)]
        json: bool,
    },
    /// Writes the blinking chessboard page for event-intrinsics, or with --tag the blinking
    /// AprilTag page for extrinsics (show it full screen).
    Pattern {
        /// HTML file to write.
        #[arg(long)]
        out: PathBuf,
        /// Show AprilTag 36h11 of this id instead of the chessboard.
        #[arg(long)]
        tag: Option<u32>,
        /// The board: chessboard:COLSxROWS:SQUARE_M or charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M
        /// (lengths are measured on the screen).
        #[arg(long, default_value = "chessboard:9x6:0.02")]
        board: String,
        /// Blink frequency, Hz: a screen cannot blink faster than half its refresh rate.
        #[arg(long, default_value_t = 10.0, value_parser = number_within(0.5, 30.0, true))]
        hz: f64,
    },
    /// RGB intrinsics from photos of a chessboard: corners with sub-pixel refinement,
    /// OpenCV's calibrateCamera, per-view residuals, outlier views rejected, a coverage report.
    RgbIntrinsics {
        /// Directory of PNG/JPEG photos of the board.
        #[arg(long, required_unless_present = "live", conflicts_with = "live")]
        images: Option<PathBuf>,
        /// Take the views from the running capture daemon's RGB frames instead, with guidance
        /// (they are kept under OUT/views/).
        #[arg(long)]
        live: bool,
        /// Views to take with --live.
        #[arg(long, default_value_t = 15, value_parser = clap::value_parser!(u32).range(5..=100))]
        views: u32,
        /// Give up --live after this long, s.
        #[arg(long, default_value_t = 180.0, value_parser = number_within(0.0, 3600.0, true))]
        timeout: f64,
        /// The target: chessboard:COLSxROWS:SQUARE_M (inner corners, metres) or
        /// charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M[:DICTIONARY] (squares, metres; partial
        /// views count; dictionary 5x5_1000 unless named).
        #[arg(long)]
        board: String,
        /// Camera model.
        #[arg(long, value_enum, default_value = "pinhole")]
        model: LensArg,
        #[command(flatten)]
        output: CalibrationOutput,
    },
}

impl CalibrateCommand {
    /// Runs the calibration step; checks exit 1 when they fail.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let config = &ctx.config;
        match self {
            CalibrateCommand::EventIntrinsics {
                raw,
                live: _,
                duration,
                board,
                window_ms,
                output,
            } => {
                let raw = match raw {
                    Some(raw) => raw,
                    None => {
                        evsbox_vision::chessboard::Board::parse(&board)?;
                        let dir = evsbox_cli::calibrate::live::views_dir(&output.out, "event")?;
                        let recording = dir.join("recording");
                        eprintln!("evsbox calibrate: live — recording {duration:.0} s of events; show the blinking pattern (evsbox calibrate pattern) at a new pose every {window_ms} ms or more");
                        let stop = supervisor::install_stop_flag()?;
                        let manifest = evsbox_cli::record::record(
                            config,
                            &recording,
                            Some(std::time::Duration::from_secs_f64(duration)),
                            &stop,
                        )?;
                        if manifest.cd_events == 0 {
                            bail!("no events arrived in {duration:.0} s: is capture running (evsbox status)?");
                        }
                        recording.join(evsbox_dataset::EVENTS_FILE)
                    }
                };
                output.print(&evsbox_cli::calibrate::event_intrinsics(
                    &raw,
                    &board,
                    window_ms,
                    &output.out,
                    output.force,
                )?)?;
            }
            CalibrateCommand::Extrinsics {
                recording,
                tag_size,
                world_tags,
                window_ms,
                output,
            } => {
                let result = evsbox_cli::calibrate::extrinsics::extrinsics(
                    &recording,
                    tag_size,
                    world_tags.as_deref(),
                    window_ms,
                    &output.out,
                    output.force,
                )?;
                print_json_or(output.json, &result, || {
                    evsbox_cli::calibrate::extrinsics::render(&result)
                })?;
            }
            CalibrateCommand::Register {
                map,
                images,
                output,
            } => {
                let features: evsbox_runtime::config::FeaturesSection =
                    config.section("features")?;
                let result = evsbox_cli::calibrate::register::register(
                    &map,
                    &images,
                    &output.out,
                    output.force,
                    &evsbox_cli::calibrate::register::FeatureSettings {
                        models_dir: features.models_dir,
                        max_features: features.max_features,
                        intra_threads: features.intra_threads,
                    },
                )?;
                print_json_or(output.json, &result, || {
                    evsbox_cli::calibrate::register::render(&result)
                })?;
            }
            CalibrateCommand::SyncCheck {
                device,
                simulate: _,
                seconds,
                rgb,
                faults,
                out,
                json,
            } => {
                use evsbox_cli::calibrate::sync_check::{render, sync_check, SyncSource};
                let source = if device {
                    SyncSource::Device(rgb)
                } else {
                    SyncSource::Simulated(evsbox_hwtest::simulation::SimulationConfig {
                        fps: rgb.fps,
                        drop_rate: faults.drop_rate,
                        double_rate: faults.double_rate,
                        drift_ppm: faults.drift_ppm,
                        ..Default::default()
                    })
                };
                let result = sync_check(&source, seconds, &out)?;
                print_json_or(json, &result, || render(&result))?;
                return Ok(verdict(result.verdict.pass));
            }
            CalibrateCommand::Verify {
                images,
                raw,
                window_ms,
                board,
                calibration,
                json,
            } => {
                let result = match (images, raw) {
                    (Some(images), _) => {
                        evsbox_cli::calibrate::verify(&images, &board, &calibration)?
                    }
                    (None, Some(raw)) => {
                        evsbox_cli::calibrate::verify_event(&raw, &board, window_ms, &calibration)?
                    }
                    (None, None) => bail!("give --images DIR or --raw FILE"),
                };
                print_json_or(json, &result, || {
                    format!("{}: {}\n", result.verdict, result.reason)
                })?;
                return Ok(verdict(result.verdict == "ok"));
            }
            CalibrateCommand::Pattern {
                out,
                tag,
                board,
                hz,
            } => {
                let page = match tag {
                    Some(id) => evsbox_cli::calibrate::tag_page(id, hz)?,
                    None => {
                        let board = evsbox_vision::chessboard::Board::parse(&board)?;
                        evsbox_cli::calibrate::pattern_page(&board, hz)?
                    }
                };
                std::fs::write(&out, page).with_context(|| format!("writing {}", out.display()))?;
                println!(
                    "wrote {}: open it in a browser, click for full screen, then record it with the event camera",
                    out.display()
                );
            }
            CalibrateCommand::RgbIntrinsics {
                images,
                live: _,
                views,
                timeout,
                board,
                model,
                output,
            } => {
                let images = match images {
                    Some(images) => images,
                    None => {
                        let parsed = evsbox_vision::chessboard::Board::parse(&board)?;
                        let dir = evsbox_cli::calibrate::live::views_dir(&output.out, "rgb")?;
                        let stop = supervisor::install_stop_flag()?;
                        evsbox_cli::calibrate::live::take_rgb_views(
                            config,
                            &parsed,
                            &dir,
                            &evsbox_cli::calibrate::live::LiveSettings {
                                views: views as usize,
                                timeout: std::time::Duration::from_secs_f64(timeout),
                                frames_per_second: 30.0,
                            },
                            &stop,
                        )?;
                        dir
                    }
                };
                output.print(&evsbox_cli::calibrate::rgb_intrinsics(
                    &images,
                    &board,
                    model.into(),
                    &output.out,
                    output.force,
                )?)?;
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
