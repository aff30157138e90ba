//! How far a map's claimed accuracy can be believed, measured on the map's own surveyed
//! images: each held-out reference image is placed again from its own keypoints against the
//! map's points re-triangulated without that image, and its true error (the survey knows the
//! pose) is divided by the accuracy the solver claims for it.
//!
//! Why this is needed: the solver's covariance comes from the inliers' residuals, which see
//! each point's own noise but not an error the map's points share — a whole region pulled the
//! same way by the same detector on the same reference photos leaves no residual and moves
//! the pose all the same. Measured (issue #20): XFeat's answers on the real facade are 3–4×
//! further off than they claim, ORB's 1.0–1.9×, with the residuals telling nothing.
//!
//! Owns: the held-out check and its figures. Never: matching descriptors (the held-out image's
//! correspondences are its own observations, so wrong matches are not part of this figure), or
//! changing the map.

use nalgebra::{Point2, Point3};

use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::pnp::{accuracy, solve_pnp, PnpSettings};
use evsbox_vision::triangulation::{triangulate, triangulation_angle_deg, View};

use crate::build::image_world_from_camera;
use crate::model::StaticMap;

/// Knobs of the check.
#[derive(Debug, Clone)]
pub struct ClaimCheckSettings {
    /// Images held out, spread evenly over the map's images (the check costs one PnP each).
    pub max_images: usize,
    /// A point is re-triangulated only from at least this many other images.
    pub min_other_views: usize,
    /// … whose rays meet at this angle at least, degrees.
    pub min_angle_deg: f64,
    /// The solver's settings (the optimizer's defaults: the map does not know the venue's).
    pub pnp: PnpSettings,
}

impl Default for ClaimCheckSettings {
    fn default() -> Self {
        Self {
            max_images: 40,
            min_other_views: 2,
            min_angle_deg: 1.5,
            pnp: PnpSettings::default(),
        }
    }
}

/// One held-out image.
#[derive(Debug, Clone, serde::Serialize)]
pub struct HeldOutImage {
    /// Its name in the map.
    pub name: String,
    /// Points it was placed from.
    pub points: usize,
    /// Distance from its surveyed position, m.
    pub error_m: f64,
    /// The solver's claimed position σ (largest axis), m.
    pub claimed_m: f64,
    /// The error's Mahalanobis distance under the claimed position covariance (χ with three
    /// degrees of freedom when the claim is right: median 1.54).
    pub mahalanobis: f64,
}

/// What the check found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ClaimCheck {
    /// Images placed (others had too few re-triangulated points or no consensus).
    pub placed: Vec<HeldOutImage>,
    /// Median over the placed images of error / claimed σ (the figure `evsbox eval` reports
    /// per method as `error_over_claimed`).
    pub median_error_over_claimed: f64,
    /// How much every claimed σ on this map is widened: the placed images' median
    /// Mahalanobis distance over a right claim's ([`CHI3_MEDIAN`]), never below 1 (a claim
    /// is never narrowed).
    pub scale: f64,
}

/// The median of χ with three degrees of freedom: the median Mahalanobis distance of a 3D
/// position error under a covariance that is right.
pub const CHI3_MEDIAN: f64 = 1.5382;

/// Runs [`held_out_claims`] and keeps its scale in `map` (left as it was when the map is too
/// small to say).
pub fn calibrate(map: &mut StaticMap, settings: &ClaimCheckSettings) -> Option<ClaimCheck> {
    let check = held_out_claims(map, settings)?;
    map.claim_scale = Some(check.scale);
    Some(check)
}

/// Holds out up to `settings.max_images` of `map`'s images in turn; None when fewer than three
/// could be placed (too small a map to say anything).
pub fn held_out_claims(map: &StaticMap, settings: &ClaimCheckSettings) -> Option<ClaimCheck> {
    let cameras: Vec<(u32, PinholeCamera)> = map
        .cameras
        .iter()
        .filter_map(|c| Some((c.id, c.pinhole()?)))
        .collect();
    let camera_of = |id: u32| cameras.iter().find(|(c, _)| *c == id).map(|(_, c)| c);
    let camera_from_world: Vec<_> = map
        .images
        .iter()
        .map(|i| image_world_from_camera(i).inverse())
        .collect();
    let image_index: std::collections::HashMap<u32, usize> = map
        .images
        .iter()
        .enumerate()
        .map(|(k, i)| (i.id, k))
        .collect();
    let index_of_image = |id: u32| image_index.get(&id).copied();
    let point_index: std::collections::HashMap<u64, usize> = map
        .points
        .iter()
        .enumerate()
        .map(|(k, p)| (p.id, k))
        .collect();
    let n = map.images.len();
    let step = (n as f64 / settings.max_images.max(1) as f64).max(1.0);
    let mut placed = Vec::new();
    let mut k = 0.0;
    while (k as usize) < n {
        let held = k as usize;
        k += step;
        let image = &map.images[held];
        let Some(camera) = camera_of(image.camera_id) else {
            continue;
        };
        let (mut points, mut pixels) = (Vec::new(), Vec::new());
        for observation in &image.observations {
            let Some(&p) = observation.point3d_id.and_then(|id| point_index.get(&id)) else {
                continue;
            };
            let views: Vec<View> = map.points[p]
                .track
                .iter()
                .filter_map(|t| {
                    let other = index_of_image(t.image_id)?;
                    if other == held {
                        return None;
                    }
                    let o = map.images[other].observations.get(t.point2d_idx as usize)?;
                    Some(View {
                        camera: camera_of(map.images[other].camera_id)?,
                        camera_from_world: &camera_from_world[other],
                        pixel: Point2::new(o.x, o.y),
                    })
                })
                .collect();
            if views.len() < settings.min_other_views {
                continue;
            }
            let Some(point) = triangulate(&views) else {
                continue;
            };
            if triangulation_angle_deg(&point, &views) < settings.min_angle_deg {
                continue;
            }
            points.push(Point3::from(point.coords));
            pixels.push(Point2::new(observation.x, observation.y));
        }
        let Ok(solution) = solve_pnp(camera, &points, &pixels, &settings.pnp) else {
            continue;
        };
        let truth = image_world_from_camera(image);
        let error_m =
            (solution.world_from_camera.translation.vector - truth.translation.vector).norm();
        let (claimed_m, _) = accuracy(&solution.covariance);
        let offset = solution.world_from_camera.translation.vector - truth.translation.vector;
        let position: nalgebra::Matrix3<f64> = solution.covariance.fixed_view::<3, 3>(0, 0).into();
        let mahalanobis = position.try_inverse().map_or(f64::INFINITY, |inverse| {
            (offset.transpose() * inverse * offset)[0].max(0.0).sqrt()
        });
        placed.push(HeldOutImage {
            mahalanobis,
            name: image.name.clone(),
            points: points.len(),
            error_m,
            claimed_m,
        });
    }
    if placed.len() < 3 {
        return None;
    }
    let median_error_over_claimed = median(
        placed
            .iter()
            .map(|p| p.error_m / p.claimed_m.max(f64::MIN_POSITIVE))
            .collect(),
    );
    let scale = (median(placed.iter().map(|p| p.mahalanobis).collect()) / CHI3_MEDIAN).max(1.0);
    Some(ClaimCheck {
        placed,
        median_error_over_claimed,
        scale,
    })
}

/// The median of a non-empty sample (the caller checked; NaN otherwise).
fn median(mut values: Vec<f64>) -> f64 {
    evsbox_vision::stats::median(&mut values).unwrap_or(f64::NAN)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Camera, Image, Observation, Point, TrackElement};
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A Gaussian sample (Box–Muller).
    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        let (a, b): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }

    /// Sixteen surveyed images along a wall of 600 points 4–9 m away, every observation off
    /// by 0.5 px of independent noise plus `shared_px` of one offset per image: the error a
    /// detector makes the same way across one photo, which no residual shows.
    fn surveyed_map(shared_px: f64, seed: u64) -> StaticMap {
        let camera = PinholeCamera::ideal(640, 480, 520.0, 520.0, 320.0, 240.0);
        let (model, params) = evsbox_vision::colmap_camera::colmap_from_camera(&camera);
        let mut map = StaticMap::empty();
        map.cameras.push(Camera {
            id: 1,
            model,
            width: 640,
            height: 480,
            params,
        });
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let positions: Vec<Point3<f64>> = (0..600)
            .map(|_| {
                Point3::new(
                    rng.random_range(-6.0..6.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(4.0..9.0),
                )
            })
            .collect();
        for (id, xyz) in positions.iter().enumerate() {
            map.points.push(Point {
                id: id as u64 + 1,
                xyz: [xyz.x, xyz.y, xyz.z],
                rgb: [0; 3],
                error: 0.0,
                track: Vec::new(),
            });
        }
        for k in 0..16u32 {
            let world_from_camera = Isometry3::from_parts(
                Translation3::new(-3.0 + 0.4 * k as f64, 0.1 * (k % 3) as f64, 0.0),
                UnitQuaternion::from_euler_angles(
                    0.02 * (k % 2) as f64,
                    0.05 * (k as f64 - 8.0) / 8.0,
                    0.0,
                ),
            );
            let camera_from_world = world_from_camera.inverse();
            let (q, t) = (
                camera_from_world.rotation,
                camera_from_world.translation.vector,
            );
            let shared = Vector2::new(gauss(&mut rng), gauss(&mut rng)) * shared_px;
            let mut observations = Vec::new();
            for (p, xyz) in positions.iter().enumerate() {
                let Some(uv) = camera.project(&(camera_from_world * xyz)) else {
                    continue;
                };
                if !(0.0..640.0).contains(&uv.x) || !(0.0..480.0).contains(&uv.y) {
                    continue;
                }
                map.points[p].track.push(TrackElement {
                    image_id: k + 1,
                    point2d_idx: observations.len() as u32,
                });
                // COLMAP's convention, as the camera's parameters are.
                observations.push(Observation {
                    x: uv.x + 0.5 + shared.x + 0.5 * gauss(&mut rng),
                    y: uv.y + 0.5 + shared.y + 0.5 * gauss(&mut rng),
                    point3d_id: Some(p as u64 + 1),
                });
            }
            map.images.push(Image {
                id: k + 1,
                qvec: [q.w, q.i, q.j, q.k],
                tvec: [t.x, t.y, t.z],
                camera_id: 1,
                name: format!("{k:02}.png"),
                observations,
            });
        }
        map
    }

    #[test]
    fn independent_noise_leaves_the_claims_as_the_solver_makes_them() {
        for seed in [1, 2, 3] {
            let check = held_out_claims(&surveyed_map(0.0, seed), &Default::default()).unwrap();
            assert_eq!(check.placed.len(), 16, "seed {seed}");
            assert!(check.scale < 1.35, "seed {seed}: scale {:.2}", check.scale);
        }
    }

    #[test]
    fn an_error_shared_across_each_photo_widens_the_claims() {
        for seed in [1, 2, 3] {
            let mut map = surveyed_map(1.5, seed);
            let check = calibrate(&mut map, &Default::default()).unwrap();
            assert!(check.scale > 2.0, "seed {seed}: scale {:.2}", check.scale);
            assert_eq!(map.claim_scale, Some(check.scale));
            // Widened, the claims cover the held-out errors as a right covariance does.
            let widened: Vec<f64> = check
                .placed
                .iter()
                .map(|p| p.mahalanobis / check.scale)
                .collect();
            assert!((median(widened) - CHI3_MEDIAN).abs() < 1e-9);
        }
    }

    #[test]
    fn a_map_too_small_to_check_says_so_and_keeps_its_scale() {
        let mut map = surveyed_map(0.0, 1);
        map.images.truncate(2);
        map.claim_scale = Some(1.3);
        assert!(calibrate(&mut map, &Default::default()).is_none());
        assert_eq!(map.claim_scale, Some(1.3));
    }
}
