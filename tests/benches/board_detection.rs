//! Chessboard detection per frame, as live calibration runs it (`Search::Live`: fast check,
//! search on a copy at most 1024 px wide, refinement at full size) beside the thorough search
//! of stored views (the baseline), in the same run: at 640×480 and at the box's 2048×1536, with
//! the board in view and without it (OpenCV's slow path). A technician waving the board at
//! 30 Hz needs a look to cost well under 33 ms.

use std::time::{Duration, Instant};

use criterion::Criterion;
use evsbox_sim::views::chessboard_image;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::chessboard::{find_corners_with, Board, Search};
use evsbox_vision::features::GrayImage;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn frame(width: u32, height: u32, with_board: bool) -> Vec<u8> {
    let f = width as f64 * 0.875;
    let camera = PinholeCamera::ideal(width, height, f, f, width as f64 / 2.0, height as f64 / 2.0);
    let square = 0.025;
    let centre = Vector3::new(4.0 * square, 2.5 * square, 0.0);
    let offset = if with_board {
        Vector3::new(0.03, -0.02, 0.55)
    } else {
        // Behind the camera: the sheet is not in view, only the wall.
        Vector3::new(0.0, 0.0, -1.0)
    };
    let pose = Isometry3::from_parts(
        Translation3::from(offset),
        UnitQuaternion::from_euler_angles(0.3, -0.25, 0.1),
    ) * Isometry3::translation(-centre.x, -centre.y, 0.0);
    chessboard_image(&camera, 9, 6, square, &pose, 1)
}

fn main() {
    let board = Board::parse("chessboard:9x6:0.025").unwrap();
    let mut criterion = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    let mut rows = Vec::new();
    for (width, height) in [(640u32, 480u32), (2048, 1536)] {
        for with_board in [true, false] {
            let pixels = frame(width, height, with_board);
            let image = GrayImage::new(width as usize, height as usize, &pixels).unwrap();
            let mut per_look = Vec::new();
            for (name, search) in [("thorough", Search::Thorough), ("live", Search::Live)] {
                let found = find_corners_with(&image, &board, search).unwrap().is_some();
                assert_eq!(found, with_board, "{name} at {width}×{height}");
                let label = format!(
                    "board/{name}/{width}x{height}/{}",
                    if with_board { "board" } else { "none" }
                );
                criterion.bench_function(&label, |b| {
                    b.iter(|| find_corners_with(&image, &board, search).unwrap())
                });
                let n = 10;
                let start = Instant::now();
                for _ in 0..n {
                    find_corners_with(&image, &board, search).unwrap();
                }
                per_look.push(start.elapsed().as_secs_f64() * 1e3 / n as f64);
            }
            rows.push((width, height, with_board, per_look[0], per_look[1]));
        }
    }
    println!("\n| frame | board | thorough (baseline) ms | live ms | live / thorough |");
    println!("|---|---|---|---|---|");
    for (w, h, with_board, thorough, live) in rows {
        println!(
            "| {w}×{h} | {} | {thorough:.1} | {live:.1} | {:.2} |",
            if with_board { "in view" } else { "none" },
            live / thorough
        );
    }
}
