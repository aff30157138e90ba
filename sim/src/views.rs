//! Still, posed views of a venue's static scene (no people), rendered and developed as the
//! box's cameras would: reference images for benchmarks and tests that need a real map and a
//! real query without generating a whole dataset.
//!
//! Owns: the ring of views around a venue's centre. Never: writes files.

use nalgebra::{Isometry3, Point3, Vector3};

use evsbox_vision::camera::PinholeCamera;

use crate::lighting::LightingKind;
use crate::render::{render, Rays, Shot};
use crate::venue::{ScenePreset, Venue};

/// A camera on a circle of radius 0.8 m around the office floor's centre at `height`, looking
/// outward (and slightly down) at bearing `angle` (rad).
pub fn office_ring_pose(angle: f64, height: f64) -> Isometry3<f64> {
    let eye = Point3::new(5.0 + 0.8 * angle.cos(), 3.5 + 0.8 * angle.sin(), height);
    crate::rig::camera_looking(&eye, &Vector3::new(angle.cos(), angle.sin(), -0.1))
}

/// `count` views of the office evenly around the ring at 1.5 m, seen by `camera`: (name,
/// world-from-camera pose, RGB), the reference images of a small real map.
pub fn office_ring(camera: PinholeCamera, count: usize) -> Vec<(String, Isometry3<f64>, Vec<u8>)> {
    (0..count)
        .map(|k| {
            let pose = office_ring_pose(k as f64 / count as f64 * std::f64::consts::TAU, 1.5);
            let rgb = shoot(ScenePreset::Office, camera, pose, k as u64);
            (format!("office/{k}.png"), pose, rgb)
        })
        .collect()
}

/// An ideal phone-like camera of `width`×`height` (focal length 0.8 × width).
pub fn phone_like(width: u32, height: u32) -> PinholeCamera {
    let f = 0.8 * width as f64;
    PinholeCamera::ideal(
        width,
        height,
        f,
        f,
        (width as f64 - 1.0) / 2.0,
        (height as f64 - 1.0) / 2.0,
    )
}

/// The static scene of `preset` (seed 1, day 0, daylight) seen by `camera` at `pose`: 8-bit
/// RGB, auto-exposed, with sensor noise drawn from `seed`.
pub fn shoot(
    preset: ScenePreset,
    camera: PinholeCamera,
    pose: Isometry3<f64>,
    seed: u64,
) -> Vec<u8> {
    let venue = Venue::new(preset, 1);
    let scene = venue.static_scene(0.0);
    let lighting = venue.lighting(LightingKind::Day);
    let rays = Rays::new(camera, 1);
    let layer = render(&Shot {
        rays: &rays,
        world_from_camera: pose,
        solids: &scene,
        lighting: &lighting,
    });
    let exposure = crate::exposure::auto_exposure(&layer.radiance, 100, 33_000);
    crate::exposure::develop(
        &layer.radiance,
        exposure,
        &mut crate::rng::stream(seed, "views"),
    )
}

/// A printed chessboard of `cols` × `rows` inner corners and squares of `square_m` (corner
/// (0, 0) at the origin of its frame, x along a row, y down the columns, z into the sheet), on
/// a white sheet one square wider all round, in front of a mid-gray wall, seen by `camera`
/// (its distortion included) from `camera_from_board`: 8-bit gray, `supersample`² samples
/// per pixel. What a technician's calibration photos look like, with known truth.
pub fn chessboard_image(
    camera: &PinholeCamera,
    cols: u32,
    rows: u32,
    square_m: f64,
    camera_from_board: &Isometry3<f64>,
    supersample: usize,
) -> Vec<u8> {
    let (c, r) = (cols as i64, rows as i64);
    printed_sheet_image(camera, camera_from_board, supersample, |bx, by| {
        // Squares: indices −1..=cols along x (the outermost are the border).
        let i = (bx / square_m).floor() as i64 + 1;
        let j = (by / square_m).floor() as i64 + 1;
        if (0..=c).contains(&i) && (0..=r).contains(&j) {
            Some(if (i + j) % 2 == 0 { 0.05 } else { 0.95 })
        } else if (-1..=c + 1).contains(&i) && (-1..=r + 1).contains(&j) {
            Some(0.95)
        } else {
            None
        }
    })
}

/// A printed ChArUco board (`board`, its face as OpenCV draws it) in the frame of
/// [`chessboard_image`]: inner corner (0, 0) at the origin, so corner id `i` lies at
/// `board.object_points()[i]`; on a white sheet one square wider all round, in front of a
/// mid-gray wall.
pub fn charuco_image(
    camera: &PinholeCamera,
    board: &evsbox_vision::chessboard::Board,
    camera_from_board: &Isometry3<f64>,
    supersample: usize,
) -> Result<Vec<u8>, evsbox_vision::chessboard::CalibrateError> {
    const PX_PER_SQUARE: u32 = 120;
    let (fw, fh, face) = board
        .charuco_face(PX_PER_SQUARE)?
        .ok_or_else(|| evsbox_vision::chessboard::CalibrateError::BadBoard("not ChArUco".into()))?;
    let square = board.square_m;
    Ok(printed_sheet_image(
        camera,
        camera_from_board,
        supersample,
        |bx, by| {
            // Face pixel of the board point: the face starts one square before corner (0, 0).
            let u = (bx / square + 1.0) * PX_PER_SQUARE as f64;
            let v = (by / square + 1.0) * PX_PER_SQUARE as f64;
            let margin = PX_PER_SQUARE as f64;
            if u >= 0.0 && v >= 0.0 && u < fw as f64 && v < fh as f64 {
                let shade = face[v as usize * fw as usize + u as usize] as f64 / 255.0;
                Some(0.05 + 0.9 * shade)
            } else if u >= -margin
                && v >= -margin
                && u < fw as f64 + margin
                && v < fh as f64 + margin
            {
                Some(0.95)
            } else {
                None
            }
        },
    ))
}

/// A flat sheet in the plane z = 0 of its frame, its reflectance at board point (x, y) given
/// by `shade` (None: off the sheet, the wall behind), seen by `camera` from
/// `camera_from_board`.
fn printed_sheet_image(
    camera: &PinholeCamera,
    camera_from_board: &Isometry3<f64>,
    supersample: usize,
    shade: impl Fn(f64, f64) -> Option<f64>,
) -> Vec<u8> {
    const WALL: f64 = 0.45;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let ss = supersample.max(1);
    let board_from_camera = camera_from_board.inverse();
    let origin = board_from_camera.translation.vector;
    let mut out = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut sum = 0.0;
            for sy in 0..ss {
                for sx in 0..ss {
                    let u = x as f64 - 0.5 + (sx as f64 + 0.5) / ss as f64;
                    let v = y as f64 - 0.5 + (sy as f64 + 0.5) / ss as f64;
                    let dir = board_from_camera.rotation * camera.ray(&nalgebra::Point2::new(u, v));
                    sum += if dir.z.abs() < 1e-12 || -origin.z / dir.z <= 0.0 {
                        WALL
                    } else {
                        let t = -origin.z / dir.z;
                        shade(origin.x + t * dir.x, origin.y + t * dir.y).unwrap_or(WALL)
                    };
                }
            }
            out[y * w + x] = (255.0 * sum / (ss * ss) as f64).round() as u8;
        }
    }
    out
}

/// One AprilTag shown in a scene: its pose in the camera, its cells
/// (`evsbox_vision::apriltag::tag_cells`), the side of its black square (m), and whether its
/// black cells are dark (a blinking tag on a screen shows them white half of the time).
#[derive(Debug, Clone, Copy)]
pub struct ShownTag {
    /// camera_from_tag, in the tag frame of `evsbox_vision::apriltag` (x right, y up, z out of
    /// the face).
    pub camera_from_tag: Isometry3<f64>,
    /// Cells, row-major from the top-left, black = true.
    pub cells: [[bool; 8]; 8],
    /// Side of the black square, m.
    pub size_m: f64,
    /// Black cells dark (false: the blink's white phase).
    pub dark: bool,
}

/// AprilTags, each on a white card two cells wider all round, in front of a mid-gray wall,
/// seen through `rays` (a camera's, distortion included, `Rays::new(camera, supersample)`):
/// 8-bit gray. The nearest card along a ray wins.
pub fn tags_image(rays: &Rays, tags: &[ShownTag]) -> Vec<u8> {
    let (w, h) = (rays.camera.width as usize, rays.camera.height as usize);
    let samples = rays.supersample.max(1).pow(2);
    // Rotation matrices: a quaternion per ray and tag costs three times as much.
    let inverse: Vec<(nalgebra::Matrix3<f64>, Vector3<f64>)> = tags
        .iter()
        .map(|t| {
            let i = t.camera_from_tag.inverse();
            (
                *i.rotation.to_rotation_matrix().matrix(),
                i.translation.vector,
            )
        })
        .collect();
    let mut out = vec![0u8; w * h];
    for (pixel, value) in out.iter_mut().enumerate() {
        let mut sum = 0.0;
        for ray in &rays.dirs[pixel * samples..(pixel + 1) * samples] {
            let mut nearest = (f64::INFINITY, 0.45);
            for (tag, (rotation, origin)) in tags.iter().zip(&inverse) {
                let dir = rotation * ray;
                if dir.z.abs() < 1e-12 {
                    continue;
                }
                let t = -origin.z / dir.z;
                if t <= 0.0 || t >= nearest.0 {
                    continue;
                }
                let cell = tag.size_m / 8.0;
                let (tx, ty) = (origin.x + t * dir.x, origin.y + t * dir.y);
                let col = ((tx + tag.size_m / 2.0) / cell).floor() as i64;
                let row = ((tag.size_m / 2.0 - ty) / cell).floor() as i64;
                if (0..8).contains(&col) && (0..8).contains(&row) {
                    let black = tag.cells[row as usize][col as usize] && tag.dark;
                    nearest = (t, if black { 0.05 } else { 0.95 });
                } else if (-2..10).contains(&col) && (-2..10).contains(&row) {
                    nearest = (t, 0.95);
                }
            }
            sum += nearest.1;
        }
        *value = (255.0 * sum / samples as f64).round() as u8;
    }
    out
}

/// What an event camera records of a pattern blinking in front of it: `toggles` phase
/// changes `half_period_us` apart from `start_us` (ON at the first, OFF at the next, …), each
/// firing every pixel of `blinking` (indices into a `width`-wide sensor) within 1 ms, plus 200
/// noise events per phase anywhere on the `width`×`height` sensor, drawn from `noise_state`
/// (xorshift; keep it across calls). Unsorted.
pub fn blinking_events(
    blinking: &[usize],
    width: usize,
    height: usize,
    start_us: u64,
    toggles: u64,
    half_period_us: u64,
    noise_state: &mut u64,
) -> Vec<evsbox_evt::codec::Event> {
    use evsbox_evt::codec::{CdEvent, Event, Polarity};
    let mut events = Vec::with_capacity(blinking.len() * toggles as usize);
    for toggle in 0..toggles {
        let t0 = start_us + toggle * half_period_us;
        let polarity = if toggle % 2 == 0 {
            Polarity::On
        } else {
            Polarity::Off
        };
        for (n, &i) in blinking.iter().enumerate() {
            events.push(Event::Cd(CdEvent {
                t_us: t0 + (n % 1000) as u64,
                x: (i % width) as u16,
                y: (i / width) as u16,
                polarity,
            }));
        }
        for _ in 0..200 {
            let noise = &mut *noise_state;
            *noise ^= *noise << 13;
            *noise ^= *noise >> 7;
            *noise ^= *noise << 17;
            events.push(Event::Cd(CdEvent {
                t_us: t0 + (*noise % (half_period_us * 4 / 5).max(1)),
                x: ((*noise >> 20) % width as u64) as u16,
                y: ((*noise >> 40) % height as u64) as u16,
                polarity: if *noise & 1 == 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            }));
        }
    }
    events
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chessboard_straight_ahead_has_its_squares_where_the_camera_projects_them() {
        let camera = phone_like(200, 150);
        let pose = Isometry3::translation(-0.1, -0.075, 1.0);
        let gray = chessboard_image(&camera, 9, 6, 0.025, &pose, 2);
        // Board point (0.0125, 0.0125) is inside square (1, 1) (black); (0.0375, 0.0125)
        // inside (2, 1) (white).
        let pixel = |bx: f64, by: f64| {
            let p = camera
                .project(&(pose * nalgebra::Point3::new(bx, by, 0.0)))
                .unwrap();
            gray[p.y.round() as usize * 200 + p.x.round() as usize]
        };
        assert!(pixel(0.0125, 0.0125) < 40);
        assert!(pixel(0.0375, 0.0125) > 215);
        assert_eq!(gray[0], 115, "the wall around the sheet");
    }

    #[test]
    fn a_ring_view_sees_the_office_walls_textured_and_exposed() {
        let camera = phone_like(80, 60);
        let rgb = shoot(ScenePreset::Office, camera, office_ring_pose(0.0, 1.5), 1);
        assert_eq!(rgb.len(), 80 * 60 * 3);
        let mean = rgb.iter().map(|&v| v as f64).sum::<f64>() / rgb.len() as f64;
        let var = rgb.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / rgb.len() as f64;
        assert!((40.0..220.0).contains(&mean), "mean {mean}");
        assert!(var.sqrt() > 10.0, "texture, std {}", var.sqrt());
        let forward = office_ring_pose(0.0, 1.5).rotation * Vector3::z();
        assert!(forward.x > 0.9, "looks outward along +x at bearing 0");
    }
}
