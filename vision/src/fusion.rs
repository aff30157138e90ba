//! Cross-view pose fusion (paper §5.4, equations 8–10, read as in `docs/cvpo.md` of the design
//! notes): the static-map pose P_s and the dynamic-map pose P_d fused on the ground plane by
//! the circle model (eq. 8) and the ellipse model (eq. 9), with the squared,
//! covariance-weighted form of eq. 10 solved on SE(3); and our improvement, one robust
//! refinement over both correspondence sets, each point weighted by its own covariance
//! propagated into the image.
//!
//! Poses are camera-to-world; covariances are over (position, rotation vector), world frame,
//! as `pnp::perturb` applies them. Owns: the fusion math. Never: matching or I/O.

use nalgebra::{Isometry3, Matrix2, Matrix3, Matrix6, Point2, Point3, Vector2, Vector3, Vector6};

use crate::camera::PinholeCamera;
use crate::pnp::perturb;

/// One pose estimate with its uncertainty.
#[derive(Debug, Clone)]
pub struct PoseEstimate {
    /// Camera-to-world.
    pub world_from_camera: Isometry3<f64>,
    /// Covariance of (position, rotation vector), world frame.
    pub covariance: Matrix6<f64>,
    /// Inliers it rests on.
    pub inliers: usize,
}

/// Knobs of the fusion (`[optimizer]` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionSettings {
    /// Weight α of the dynamic estimate in eq. 10 (the paper sweeps 0.5–2; default 1).
    pub alpha: f64,
    /// Radius of the circle model, m; None = 2 σ of the static position on the ground plane.
    pub circle_radius_m: Option<f64>,
    /// The ellipse model's semi-axes are this many σ of the dynamic position.
    pub ellipse_sigmas: f64,
}

impl Default for FusionSettings {
    fn default() -> Self {
        Self {
            alpha: 1.0,
            circle_radius_m: None,
            ellipse_sigmas: 2.0,
        }
    }
}

/// Which estimates the fused pose rests on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kept {
    /// Both agree (the circle point lies inside the ellipse).
    Both,
    /// Only the static one (the dynamic one was inconsistent).
    Static,
    /// Only the dynamic one (the static one was inconsistent: the scene changed).
    Dynamic,
}

/// The fused pose and why.
#[derive(Debug, Clone)]
pub struct FusedPose {
    /// Camera-to-world.
    pub world_from_camera: Isometry3<f64>,
    /// Its covariance.
    pub covariance: Matrix6<f64>,
    /// What it rests on.
    pub kept: Kept,
    /// In words, for the answer and the log.
    pub reason: String,
}

/// The tangent difference a ⊖ b: (position difference, rotation vector of a · b⁻¹).
pub fn difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Vector6<f64> {
    let dt = a.translation.vector - b.translation.vector;
    let dr = (a.rotation * b.rotation.inverse()).scaled_axis();
    Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z)
}

/// Eq. 10 as min ‖P ⊖ P_s‖²_{Σ_s⁻¹} + α ‖P ⊖ P_d‖²_{Σ_d⁻¹}, by Gauss–Newton on the tangent
/// space (three steps converge: the problem is quadratic up to the rotation's curvature).
pub fn weighted_mean(
    s: &PoseEstimate,
    d: &PoseEstimate,
    alpha: f64,
) -> Option<(Isometry3<f64>, Matrix6<f64>)> {
    let info_s = s.covariance.try_inverse()?;
    let info_d = d.covariance.try_inverse()? * alpha;
    let information = info_s + info_d;
    let covariance = information.try_inverse()?;
    let mut pose = s.world_from_camera;
    for _ in 0..3 {
        let to_s = difference(&s.world_from_camera, &pose);
        let to_d = difference(&d.world_from_camera, &pose);
        let step = covariance * (info_s * to_s + info_d * to_d);
        pose = perturb(&pose, &step);
    }
    Some((pose, covariance))
}

fn ground_block(c: &Matrix6<f64>) -> Matrix2<f64> {
    c.fixed_view::<2, 2>(0, 0).into()
}

fn ground(p: &Isometry3<f64>) -> Vector2<f64> {
    Vector2::new(p.translation.vector.x, p.translation.vector.y)
}

/// Mahalanobis distance of `x` from `centre` under `covariance` (∞ when singular).
fn mahalanobis(x: &Vector2<f64>, centre: &Vector2<f64>, covariance: &Matrix2<f64>) -> f64 {
    match covariance.try_inverse() {
        Some(inv) => ((x - centre).transpose() * inv * (x - centre))[0]
            .max(0.0)
            .sqrt(),
        None => f64::INFINITY,
    }
}

/// Fuses P_s and P_d by the circle and ellipse models (eqs. 8–9) and eq. 10.
pub fn cvpo(s: &PoseEstimate, d: &PoseEstimate, settings: &FusionSettings) -> FusedPose {
    let (ps, pd) = (ground(&s.world_from_camera), ground(&d.world_from_camera));
    let cov_s = ground_block(&s.covariance);
    let cov_d = ground_block(&d.covariance);
    let radius = settings
        .circle_radius_m
        .unwrap_or_else(|| 2.0 * cov_s.symmetric_eigenvalues().max().max(0.0).sqrt());
    let distance = (pd - ps).norm();
    // The ellipse of eq. 9: semi-axes ellipse_sigmas × the dynamic position's σ along its
    // principal axes (elongated along the box camera's viewing rays).
    let ellipse = cov_d * (settings.ellipse_sigmas * settings.ellipse_sigmas);
    let circle_point = if distance > 1e-12 {
        ps + (pd - ps) * (radius.min(distance) / distance)
    } else {
        ps
    };
    let inside = mahalanobis(&circle_point, &pd, &ellipse) <= 1.0;
    if distance <= radius || inside {
        if let Some((pose, covariance)) = weighted_mean(s, d, settings.alpha) {
            // Eq. 8: on the line through p_s and p_d, not beyond the circle: the weighted mean
            // is moved onto the segment if the rotation coupling pushed it off.
            let mut pose = pose;
            let fused = ground(&pose);
            let along = if distance > 1e-12 {
                ((fused - ps).dot(&(pd - ps)) / distance).clamp(0.0, radius.min(distance))
            } else {
                0.0
            };
            let on_line = if distance > 1e-12 {
                ps + (pd - ps) * (along / distance)
            } else {
                ps
            };
            pose.translation.vector.x = on_line.x;
            pose.translation.vector.y = on_line.y;
            return FusedPose {
                world_from_camera: pose,
                covariance,
                kept: Kept::Both,
                reason: format!(
                    "static and dynamic agree ({distance:.2} m apart, circle radius {radius:.2} m)"
                ),
            };
        }
    }
    // One estimate is inconsistent: the larger error is discarded — keep the estimate that
    // lies closer (normalized) to the other's region.
    let static_in_dynamic = mahalanobis(&ps, &pd, &cov_d);
    let dynamic_in_static = mahalanobis(&pd, &ps, &cov_s);
    if static_in_dynamic <= dynamic_in_static {
        FusedPose {
            world_from_camera: s.world_from_camera,
            covariance: s.covariance,
            kept: Kept::Static,
            reason: format!(
                "dynamic estimate discarded: {distance:.2} m from the static one, {dynamic_in_static:.1} σ outside it"
            ),
        }
    } else {
        FusedPose {
            world_from_camera: d.world_from_camera,
            covariance: d.covariance,
            kept: Kept::Dynamic,
            reason: format!(
                "static estimate discarded: {distance:.2} m from the dynamic one, {static_in_dynamic:.1} σ outside it"
            ),
        }
    }
}

/// A correspondence for the joint refinement: world point, its covariance (zero for static
/// points), the observed pixel.
#[derive(Debug, Clone, Copy)]
pub struct WeightedMatch {
    /// World point, m.
    pub point: Point3<f64>,
    /// Its covariance, m².
    pub covariance: Matrix3<f64>,
    /// Observed pixel.
    pub pixel: Point2<f64>,
    /// How much this match's information is overstated for the claimed covariance: above 1
    /// where its map shares an error the residuals do not show (a static map's claim scale).
    /// It widens the covariance that [`joint_refine`] returns, not the fit's weights.
    pub sigma_scale: f64,
}

/// Knobs of the joint refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointSettings {
    /// Pixel noise, px.
    pub sigma_px: f64,
    /// Huber threshold on the whitened residual (in σ).
    pub huber: f64,
    /// Levenberg–Marquardt iterations.
    pub iterations: usize,
}

impl Default for JointSettings {
    fn default() -> Self {
        Self {
            sigma_px: 1.0,
            huber: 2.0,
            iterations: 15,
        }
    }
}

/// Whitened residual of one match: L⁻¹ (π(T, X) − u) with L Lᵀ = J Σ_X Jᵀ + σ² I; its norm
/// is the match's residual in standard deviations.
pub fn whitened_residual(
    camera: &PinholeCamera,
    camera_from_world: &Isometry3<f64>,
    m: &WeightedMatch,
    sigma_px: f64,
) -> Option<Vector2<f64>> {
    let p = camera_from_world * m.point;
    let uv = camera.project(&p)?;
    let r = Vector2::new(uv.x - m.pixel.x, uv.y - m.pixel.y);
    // Projection Jacobian of the ideal pinhole (distortion changes it little).
    let (x, y, z) = (p.x, p.y, p.z);
    let j = nalgebra::Matrix2x3::new(
        camera.fx / z,
        0.0,
        -camera.fx * x / (z * z),
        0.0,
        camera.fy / z,
        -camera.fy * y / (z * z),
    );
    let r_cw = camera_from_world.rotation.to_rotation_matrix();
    let cov_cam = r_cw.matrix() * m.covariance * r_cw.matrix().transpose();
    let image_cov = j * cov_cam * j.transpose() + Matrix2::identity() * (sigma_px * sigma_px);
    let l = image_cov.cholesky()?;
    l.l().solve_lower_triangular(&r)
}

/// Our improvement: one pose refined on all inlier correspondences of both layers, each
/// weighted by its image-space covariance, with a Huber loss. Returns the pose and its
/// covariance, or None when the problem is singular.
pub fn joint_refine(
    camera: &PinholeCamera,
    initial: &Isometry3<f64>,
    matches: &[WeightedMatch],
    settings: &JointSettings,
) -> Option<(Isometry3<f64>, Matrix6<f64>)> {
    if matches.len() < 6 {
        return None;
    }
    // One match at `pose`: its whitened residual, that residual's Jacobian, its Huber weight.
    let linearize = |pose: &Isometry3<f64>,
                     camera_from_world: &Isometry3<f64>,
                     m: &WeightedMatch|
     -> Option<(Vector2<f64>, nalgebra::Matrix2x6<f64>, f64)> {
        let r = whitened_residual(camera, camera_from_world, m, settings.sigma_px)?;
        let norm = r.norm();
        let weight = if norm <= settings.huber {
            1.0
        } else {
            settings.huber / norm
        };
        let mut jac = nalgebra::Matrix2x6::zeros();
        for k in 0..6 {
            let step = if k < 3 { 1e-6 } else { 1e-7 };
            let mut delta = Vector6::zeros();
            delta[k] = step;
            let plus = whitened_residual(
                camera,
                &perturb(pose, &delta).inverse(),
                m,
                settings.sigma_px,
            )?;
            jac.set_column(k, &((plus - r) / step));
        }
        Some((r, jac, weight))
    };
    let cost_and_system = |pose: &Isometry3<f64>| -> Option<(f64, Matrix6<f64>, Vector6<f64>)> {
        let camera_from_world = pose.inverse();
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        let mut cost = 0.0;
        for m in matches {
            let (r, jac, weight) = linearize(pose, &camera_from_world, m)?;
            let norm = r.norm();
            cost += if norm <= settings.huber {
                norm * norm / 2.0
            } else {
                settings.huber * (norm - settings.huber / 2.0)
            };
            h += jac.transpose() * jac * weight;
            g += jac.transpose() * r * weight;
        }
        Some((cost, h, g))
    };
    let mut pose = *initial;
    let (mut cost, mut h, mut g) = cost_and_system(&pose)?;
    let mut lambda = 1e-3;
    for _ in 0..settings.iterations {
        let damped = h + Matrix6::from_diagonal(&h.diagonal()) * lambda;
        let step = -damped.try_inverse()? * g;
        let candidate = perturb(&pose, &step);
        match cost_and_system(&candidate) {
            Some((c, hc, gc)) if c < cost => {
                pose = candidate;
                (cost, h, g) = (c, hc, gc);
                lambda = (lambda / 3.0).max(1e-9);
                if step.norm() < 1e-10 {
                    break;
                }
            }
            _ => lambda *= 4.0,
        }
    }
    // The claim: each match's information over its sigma_scale² (the fit above is not
    // re-weighted by it, so the pose is what it was without a scale), times the fit's a
    // posteriori variance factor — its weighted whitened χ² over the degrees of freedom, at
    // least 0.25 — as the static solver's covariance follows its residuals. A `sigma_px`
    // that the keypoints beat (SIFT's are placed to a fraction of a pixel) would otherwise
    // claim 2–3× too wide (measured: true error / claimed σ 0.42 on the office, 0.43 on the
    // facade; with the factor 0.80 and 0.85, ORB's 0.70 and 0.68 become 0.91 and 0.71).
    let camera_from_world = pose.inverse();
    let mut claimed = Matrix6::zeros();
    let mut chi2 = 0.0;
    for m in matches {
        let (r, jac, weight) = linearize(&pose, &camera_from_world, m)?;
        claimed += jac.transpose() * jac * (weight / (m.sigma_scale * m.sigma_scale));
        chi2 += weight * r.norm_squared();
    }
    let variance_factor = crate::pnp::a_posteriori_variance(chi2, 2 * matches.len());
    Some((pose, claimed.try_inverse()? * variance_factor))
}

/// A ground-plane direction for logs: where the dynamic estimate lies from the static one.
pub fn bearing_deg(from: &Isometry3<f64>, to: &Isometry3<f64>) -> f64 {
    let d: Vector3<f64> = to.translation.vector - from.translation.vector;
    d.y.atan2(d.x).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn estimate(x: f64, y: f64, sigma_x: f64, sigma_y: f64) -> PoseEstimate {
        let mut covariance = Matrix6::identity() * 1e-4;
        covariance[(0, 0)] = sigma_x * sigma_x;
        covariance[(1, 1)] = sigma_y * sigma_y;
        covariance[(2, 2)] = 0.01;
        PoseEstimate {
            world_from_camera: Isometry3::from_parts(
                Translation3::new(x, y, 1.5),
                UnitQuaternion::from_euler_angles(-1.5, 0.0, 0.2),
            ),
            covariance,
            inliers: 50,
        }
    }

    #[test]
    fn agreeing_estimates_are_averaged_by_their_weights() {
        let s = estimate(0.0, 0.0, 0.1, 0.1);
        let d = estimate(0.1, 0.0, 0.1, 0.4);
        let fused = cvpo(&s, &d, &FusionSettings::default());
        assert_eq!(fused.kept, Kept::Both, "{}", fused.reason);
        let x = fused.world_from_camera.translation.vector.x;
        assert!(
            (x - 0.05).abs() < 1e-6,
            "equal x weights: the midpoint, got {x}"
        );
        assert!(fused.covariance[(0, 0)] < s.covariance[(0, 0)]);
    }

    #[test]
    fn an_inconsistent_estimate_is_discarded() {
        // The static pose is 3 m off (the scene changed), far outside the precise dynamic
        // estimate's ellipse; the dynamic pose lies well inside the wide static uncertainty.
        let s = estimate(3.0, 0.0, 2.0, 2.0);
        let d = estimate(0.0, 0.0, 0.1, 0.1);
        let fused = cvpo(
            &s,
            &d,
            &FusionSettings {
                circle_radius_m: Some(0.2),
                ..Default::default()
            },
        );
        assert_eq!(fused.kept, Kept::Dynamic, "{}", fused.reason);
        assert_eq!(fused.world_from_camera, d.world_from_camera);
        // And the other way round: the dynamic estimate is 3 m off across its ellipse's short
        // axis (vague along x only), the static one precise.
        let s = estimate(0.0, 0.0, 0.05, 0.05);
        let d = estimate(0.0, 3.0, 2.0, 0.1);
        let fused = cvpo(
            &s,
            &d,
            &FusionSettings {
                circle_radius_m: Some(0.2),
                ..Default::default()
            },
        );
        assert_eq!(fused.kept, Kept::Static, "{}", fused.reason);
    }

    #[test]
    fn the_circle_point_inside_the_ellipse_is_taken_on_the_segment() {
        // 1 m apart, circle radius 0.3 m; the dynamic ellipse is long along x (its viewing
        // ray), so the circle point 0.3 m from p_s lies inside it.
        let s = estimate(0.0, 0.0, 0.15, 0.15);
        let d = estimate(1.0, 0.0, 0.5, 0.05);
        let fused = cvpo(
            &s,
            &d,
            &FusionSettings {
                circle_radius_m: Some(0.3),
                ..Default::default()
            },
        );
        assert_eq!(fused.kept, Kept::Both, "{}", fused.reason);
        let p = fused.world_from_camera.translation.vector;
        assert!(p.y.abs() < 1e-9 && p.x > 0.0 && p.x <= 0.3 + 1e-9, "{p}");
    }

    #[test]
    fn joint_claim_follows_the_residuals_not_only_the_assumed_pixel_noise() {
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        let truth = Isometry3::from_parts(
            Translation3::new(0.5, -1.0, 1.4),
            UnitQuaternion::from_euler_angles(-1.5, 0.05, 0.3),
        );
        // Exact points seen with ±noise px on each axis (alternating, so the pose stays).
        let with_noise = |noise: f64| -> Vec<WeightedMatch> {
            (0..60)
                .map(|i| {
                    let (u, v) = (40.0 + (i % 10) as f64 * 60.0, 40.0 + (i / 10) as f64 * 70.0);
                    let ray = camera.ray(&Point2::new(u, v));
                    let sign = if (i + i / 10) % 2 == 0 { 1.0 } else { -1.0 };
                    WeightedMatch {
                        point: truth * Point3::from(ray / ray.z * (3.0 + (i % 7) as f64)),
                        covariance: Matrix3::zeros(),
                        pixel: Point2::new(u + sign * noise, v - sign * noise),
                        sigma_scale: 1.0,
                    }
                })
                .collect()
        };
        let variance = |noise: f64| {
            let (_, covariance) = joint_refine(
                &camera,
                &truth,
                &with_noise(noise),
                &JointSettings::default(),
            )
            .unwrap();
            covariance[(0, 0)]
        };
        // sigma_px is 1: noise of 1.2 px per axis is 1.44× its variance, 0.3 px is below the
        // 0.25 floor; the claims differ by about 1.44 / 0.25 = 5.8.
        let (precise, noisy) = (variance(0.3), variance(1.2));
        assert!(
            noisy / precise > 4.0 && noisy / precise < 7.0,
            "{noisy} / {precise} = {}",
            noisy / precise
        );
    }

    #[test]
    fn joint_refinement_trusts_precise_points_and_tolerates_ray_elongated_ones() {
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        let truth = Isometry3::from_parts(
            Translation3::new(0.5, -1.0, 1.4),
            UnitQuaternion::from_euler_angles(-1.5, 0.05, 0.3),
        );
        let mut matches = Vec::new();
        for i in 0..60 {
            let (u, v) = (40.0 + (i % 10) as f64 * 60.0, 40.0 + (i / 10) as f64 * 70.0);
            let depth = 3.0 + (i % 7) as f64;
            let ray = camera.ray(&Point2::new(u, v));
            let world = truth * Point3::from(ray / ray.z * depth);
            let dynamic = i % 2 == 0;
            // Dynamic points: pushed 0.5 m along a ray from a box camera at (5, 5, 4.5), with
            // a covariance that says so; static points exact.
            let (point, covariance) = if dynamic {
                let from_box = (world - Point3::new(5.0, 5.0, 4.5)).normalize();
                let sigma = 0.5;
                (
                    world + from_box * 0.5,
                    from_box * from_box.transpose() * (sigma * sigma) + Matrix3::identity() * 1e-4,
                )
            } else {
                (world, Matrix3::zeros())
            };
            matches.push(WeightedMatch {
                point,
                covariance,
                pixel: Point2::new(u, v),
                sigma_scale: 1.0,
            });
        }
        let start = perturb(&truth, &Vector6::new(0.2, -0.1, 0.05, 0.02, -0.01, 0.03));
        let (pose, covariance) =
            joint_refine(&camera, &start, &matches, &JointSettings::default()).unwrap();
        let error = (pose.translation.vector - truth.translation.vector).norm();
        assert!(error < 0.03, "{error} m");
        // Without the covariances the biased dynamic points pull the pose away.
        let flat: Vec<WeightedMatch> = matches
            .iter()
            .map(|m| WeightedMatch {
                covariance: Matrix3::zeros(),
                ..*m
            })
            .collect();
        let (naive, _) = joint_refine(&camera, &start, &flat, &JointSettings::default()).unwrap();
        let naive_error = (naive.translation.vector - truth.translation.vector).norm();
        assert!(
            naive_error > 2.0 * error,
            "weighted {error} vs unweighted {naive_error}"
        );
        assert!(covariance[(0, 0)] > 0.0);
        // A claim scale widens the covariance, not the pose: ×2 on every match is ×4 on
        // the variance; on the static (exact) matches only, something between.
        let scaled = |static_scale: f64, dynamic_scale: f64| -> Vec<WeightedMatch> {
            matches
                .iter()
                .map(|m| WeightedMatch {
                    sigma_scale: if m.covariance == Matrix3::zeros() {
                        static_scale
                    } else {
                        dynamic_scale
                    },
                    ..*m
                })
                .collect()
        };
        let settings = JointSettings::default();
        let (same, wider) = joint_refine(&camera, &start, &scaled(2.0, 1.0), &settings).unwrap();
        let (also_same, four) =
            joint_refine(&camera, &start, &scaled(2.0, 2.0), &settings).unwrap();
        assert_eq!((same, also_same), (pose, pose));
        for k in 0..6 {
            assert!(
                (four[(k, k)] / covariance[(k, k)] - 4.0).abs() < 1e-6,
                "{k}"
            );
            assert!(
                wider[(k, k)] > covariance[(k, k)] && wider[(k, k)] < four[(k, k)],
                "{k}"
            );
        }
    }
}
