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

#[cfg(test)]
mod tests {
    use super::*;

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
