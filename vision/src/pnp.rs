//! Absolute pose from 2D–3D matches (paper §5.4, the P_s and P_d of equations 6–7): OpenCV's
//! RANSAC over a minimal solver (SQPnP on the sample), Levenberg–Marquardt refinement on the
//! inliers, then this module's own checks — enough inliers, image coverage that is not a line,
//! a well-conditioned solution — and the pose covariance from the Jacobian at the solution,
//! scaled by the inlier residual. A query that fails a check gets the reason, never a guess.
//!
//! Owns: PnP and its uncertainty. Never: matching (the caller brings correspondences).

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
    Vector6,
};
use opencv::core::{Mat, Point2d, Point3d, TermCriteria, Vector};
use opencv::prelude::*;

use crate::camera::PinholeCamera;
use crate::opencv_backend::OpencvError;

/// Knobs of the solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpSettings {
    /// RANSAC inlier threshold, px.
    pub reprojection_px: f64,
    /// RANSAC iterations.
    pub iterations: i32,
    /// RANSAC confidence.
    pub confidence: f64,
    /// Fewest inliers of an accepted pose.
    pub min_inliers: usize,
    /// Least spread of the inliers in the image: the smaller standard deviation of their
    /// pixel coordinates along the principal axes, px (a line of points fixes no pose).
    pub min_spread_px: f64,
    /// A pose is refused as ambiguous when the matches it leaves out hold a second consensus
    /// with at least this share of its inliers, on a pose that contradicts it (most of its
    /// inliers fall outside the threshold there): a repeated structure — two identical walls,
    /// a row of identical shop fronts — seen from a view that cannot tell which one it is.
    /// 0 turns the check off.
    pub ambiguity_ratio: f64,
}

impl Default for PnpSettings {
    fn default() -> Self {
        Self {
            reprojection_px: 4.0,
            iterations: 1000,
            confidence: 0.999,
            min_inliers: 12,
            min_spread_px: 8.0,
            // Set before any measurement: a rival half as well supported as the answer is not
            // noise (README, Maps → "Two poses that both fit").
            ambiguity_ratio: 0.5,
        }
    }
}

/// Why no pose was given.
#[derive(Debug, thiserror::Error)]
pub enum PnpError {
    /// Fewer correspondences than the solver needs.
    #[error("{have} correspondences, at least {need} are needed")]
    TooFewCorrespondences {
        /// Given.
        have: usize,
        /// Needed.
        need: usize,
    },
    /// RANSAC found no pose that enough points agree with.
    #[error("no consensus: {inliers} inliers, {need} needed")]
    NoConsensus {
        /// Best inlier count.
        inliers: usize,
        /// Needed.
        need: usize,
    },
    /// The inliers do not fix a pose.
    #[error("degenerate geometry: {0}")]
    Degenerate(String),
    /// Two poses that contradict each other are each supported by enough matches.
    #[error(
        "ambiguous: {inliers} matches support one pose and {rival_inliers} others one {apart_m:.2} m and {apart_deg:.1}° away (a repeated structure?)"
    )]
    Ambiguous {
        /// Inliers of the better-supported pose.
        inliers: usize,
        /// Inliers of its rival, among the matches the first leaves out.
        rival_inliers: usize,
        /// Distance between the two camera positions, m.
        apart_m: f64,
        /// Angle between the two orientations, degrees.
        apart_deg: f64,
    },
    /// OpenCV failed.
    #[error(transparent)]
    OpenCv(#[from] OpencvError),
}

/// A pose and how well it is known.
#[derive(Debug, Clone)]
pub struct PnpSolution {
    /// Camera-to-world.
    pub world_from_camera: Isometry3<f64>,
    /// Indices of the inlier correspondences.
    pub inliers: Vec<usize>,
    /// RMS reprojection error of the inliers, px.
    pub rms_px: f64,
    /// Covariance of (position x, y, z in m; rotation vector in rad, world frame) — the
    /// perturbation T' = (exp(δθ), t + δt) · T, i.e. position first, then orientation.
    pub covariance: Matrix6<f64>,
}

fn cv(e: opencv::Error) -> PnpError {
    PnpError::OpenCv(OpencvError::from(e))
}

/// Reprojection residuals (2 per point) of `camera_from_world`.
fn residuals(
    camera: &PinholeCamera,
    camera_from_world: &Isometry3<f64>,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    indices: &[usize],
) -> Vec<f64> {
    let mut out = Vec::with_capacity(indices.len() * 2);
    for &i in indices {
        match camera.project(&(camera_from_world * points[i])) {
            Some(p) => {
                out.push(p.x - pixels[i].x);
                out.push(p.y - pixels[i].y);
            }
            None => {
                out.push(1e3);
                out.push(1e3);
            }
        }
    }
    out
}

/// Applies a world-frame perturbation (δt, δθ) to a camera-to-world pose.
pub fn perturb(world_from_camera: &Isometry3<f64>, delta: &Vector6<f64>) -> Isometry3<f64> {
    let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5]));
    Isometry3::from_parts(
        Translation3::from(
            world_from_camera.translation.vector + Vector3::new(delta[0], delta[1], delta[2]),
        ),
        rotation * world_from_camera.rotation,
    )
}

/// The variance of a 6-DoF pose fit's residuals as the fit itself measures it: their sum of
/// squares over the degrees of freedom (`residuals` − 6), at least 0.25 (half the assumed
/// unit of noise: a perfect synthetic fit must not claim zero uncertainty). The static
/// solver's covariance and the joint refinement's claim both scale by it.
pub fn a_posteriori_variance(sum_of_squares: f64, residuals: usize) -> f64 {
    let degrees_of_freedom = (residuals as f64 - 6.0).max(1.0);
    (sum_of_squares / degrees_of_freedom).max(0.25)
}

/// Covariance of the pose from the numerical Jacobian of the inlier residuals, scaled by their
/// variance. None when the normal matrix is singular.
fn pose_covariance(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    inliers: &[usize],
) -> Option<Matrix6<f64>> {
    let base = residuals(
        camera,
        &world_from_camera.inverse(),
        points,
        pixels,
        inliers,
    );
    let n = base.len();
    let mut jacobian = nalgebra::DMatrix::<f64>::zeros(n, 6);
    for k in 0..6 {
        let step = if k < 3 { 1e-5 } else { 1e-6 };
        let mut delta = Vector6::zeros();
        delta[k] = step;
        let plus = residuals(
            camera,
            &perturb(world_from_camera, &delta).inverse(),
            points,
            pixels,
            inliers,
        );
        delta[k] = -step;
        let minus = residuals(
            camera,
            &perturb(world_from_camera, &delta).inverse(),
            points,
            pixels,
            inliers,
        );
        for r in 0..n {
            jacobian[(r, k)] = (plus[r] - minus[r]) / (2.0 * step);
        }
    }
    let rss: f64 = base.iter().map(|r| r * r).sum();
    let variance = a_posteriori_variance(rss, n);
    let normal: Matrix6<f64> = (jacobian.transpose() * &jacobian)
        .fixed_view::<6, 6>(0, 0)
        .into();
    Some(normal.try_inverse()? * variance)
}

/// The smaller principal standard deviation of the inliers' pixels.
fn spread_px(pixels: &[Point2<f64>], inliers: &[usize]) -> f64 {
    let n = inliers.len() as f64;
    let mean = inliers.iter().fold(Vector3::zeros(), |acc, &i| {
        acc + Vector3::new(pixels[i].x, pixels[i].y, 0.0)
    }) / n;
    let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
    for &i in inliers {
        let (dx, dy) = (pixels[i].x - mean.x, pixels[i].y - mean.y);
        xx += dx * dx;
        xy += dx * dy;
        yy += dy * dy;
    }
    let (xx, xy, yy) = (xx / n, xy / n, yy / n);
    let half_trace = (xx + yy) / 2.0;
    let det = xx * yy - xy * xy;
    let smaller = half_trace - (half_trace * half_trace - det).max(0.0).sqrt();
    smaller.max(0.0).sqrt()
}

/// One solve's correspondences, as the caller gave them and as OpenCV takes them (a fisheye
/// camera's pixels undistorted to normalized coordinates), with the solver's knobs.
struct Problem<'a> {
    camera: &'a PinholeCamera,
    points: &'a [Point3<f64>],
    pixels: &'a [Point2<f64>],
    settings: &'a PnpSettings,
    object: Vector<Point3d>,
    image: Vector<Point2d>,
    k: Mat,
    dist: Mat,
    /// The inlier threshold in the units of `image`.
    threshold: f64,
}

impl<'a> Problem<'a> {
    fn new(
        camera: &'a PinholeCamera,
        points: &'a [Point3<f64>],
        pixels: &'a [Point2<f64>],
        settings: &'a PnpSettings,
    ) -> Result<Self, PnpError> {
        let object = points.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        let pixels_cv = pixels.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        // OpenCV's PnP knows only Brown–Conrady distortion: a fisheye camera's pixels go in as
        // undistorted normalized coordinates (identity camera matrix, threshold scaled by f).
        let (image, k, dist) = crate::opencv_backend::pnp_inputs(camera, pixels_cv).map_err(cv)?;
        let threshold = if camera.model == crate::camera::LensModel::KannalaBrandt {
            settings.reprojection_px / camera.fx.max(camera.fy)
        } else {
            settings.reprojection_px
        };
        Ok(Self {
            camera,
            points,
            pixels,
            settings,
            object,
            image,
            k,
            dist,
            threshold,
        })
    }

    /// The correspondences at `indices`, as OpenCV takes them.
    fn select(&self, indices: &[usize]) -> (Vector<Point3d>, Vector<Point2d>) {
        (
            indices
                .iter()
                .map(|&i| self.object.get(i).unwrap_or_default())
                .collect(),
            indices
                .iter()
                .map(|&i| self.image.get(i).unwrap_or_default())
                .collect(),
        )
    }

    /// OpenCV's RANSAC (SQPnP on each sample) over the correspondences at `indices` (None:
    /// all of them): the pose as OpenCV's (rvec, tvec) and its inliers' indices into the whole
    /// set, or None when it found none.
    fn ransac(
        &self,
        indices: Option<&[usize]>,
    ) -> Result<Option<(Mat, Mat, Vec<usize>)>, PnpError> {
        let subset = indices.map(|indices| self.select(indices));
        let (object, image) = match &subset {
            Some((object, image)) => (object, image),
            None => (&self.object, &self.image),
        };
        let mut rvec = Mat::default();
        let mut tvec = Mat::default();
        let mut inlier_mat = Mat::default();
        let found = opencv::calib3d::solve_pnp_ransac(
            object,
            image,
            &self.k,
            &self.dist,
            &mut rvec,
            &mut tvec,
            false,
            self.settings.iterations,
            self.threshold as f32,
            self.settings.confidence,
            &mut inlier_mat,
            opencv::calib3d::SOLVEPNP_SQPNP,
        )
        .map_err(cv)?;
        if !found || inlier_mat.empty() {
            return Ok(None);
        }
        let inliers = (0..inlier_mat.rows())
            .filter_map(|r| inlier_mat.at_2d::<i32>(r, 0).ok().map(|&v| v as usize))
            .map(|j| indices.map_or(j, |indices| indices[j]))
            .collect();
        Ok(Some((rvec, tvec, inliers)))
    }

    /// Levenberg–Marquardt on the correspondences at `indices`, from (and into) OpenCV's
    /// (`rvec`, `tvec`); the refined camera-from-world.
    fn refine(
        &self,
        indices: &[usize],
        rvec: &mut Mat,
        tvec: &mut Mat,
    ) -> Result<Isometry3<f64>, PnpError> {
        let (object, image) = self.select(indices);
        let criteria = TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            30,
            1e-10,
        )
        .map_err(cv)?;
        opencv::calib3d::solve_pnp_refine_lm(
            &object, &image, &self.k, &self.dist, rvec, tvec, criteria,
        )
        .map_err(cv)?;
        isometry(rvec, tvec)
    }

    /// The correspondences within the inlier threshold of `camera_from_world`, among
    /// `indices`.
    fn consistent(&self, camera_from_world: &Isometry3<f64>, indices: &[usize]) -> Vec<usize> {
        let threshold2 = self.settings.reprojection_px * self.settings.reprojection_px;
        let r = residuals(
            self.camera,
            camera_from_world,
            self.points,
            self.pixels,
            indices,
        );
        indices
            .iter()
            .enumerate()
            .filter(|&(j, _)| r[2 * j].powi(2) + r[2 * j + 1].powi(2) <= threshold2)
            .map(|(_, &i)| i)
            .collect()
    }

    /// Refuses the pose `camera_from_world` when the matches it leaves out agree on a rival
    /// pose that contradicts it (`PnpSettings::ambiguity_ratio`). Why it is needed: in a hall
    /// with two identical walls, a view of one matches the other's points just as well,
    /// RANSAC takes whichever consensus is larger, and the answer is a pose on the wrong side
    /// of the hall that claims centimetres — the residuals cannot see it (measured: synthetic
    /// atrium, 15–16 m and 180° off with ±0.1 m claimed).
    fn check_rival(
        &self,
        camera_from_world: &Isometry3<f64>,
        inliers: &[usize],
    ) -> Result<(), PnpError> {
        let settings = self.settings;
        let need = (settings.ambiguity_ratio * inliers.len() as f64).ceil() as usize;
        let need = need.max(settings.min_inliers.max(6));
        let mut is_inlier = vec![false; self.points.len()];
        for &i in inliers {
            is_inlier[i] = true;
        }
        let left_out: Vec<usize> = (0..self.points.len()).filter(|&i| !is_inlier[i]).collect();
        if left_out.len() < need {
            return Ok(());
        }
        // Look only where RANSAC can find the rival: with fewer than one all-rival sample of
        // five expected over the iterations, a rival of `need` would go unseen anyway, and the
        // search would cost as much as the answer's own (measured: +45 ms on a 1920×1440 query
        // of 22 inliers, half the query). AP3P on four points was tried to make it cheaper and
        // missed a quarter of the rivals SQPnP finds (README).
        let share = need as f64 / left_out.len() as f64;
        if settings.iterations as f64 * share.powi(5) < 1.0 {
            return Ok(());
        }
        let Some((mut rvec, mut tvec, sample)) = self.ransac(Some(&left_out))? else {
            return Ok(());
        };
        // Refined as the answer is, on its inliers, before counting.
        let rival = self.refine(&sample, &mut rvec, &mut tvec)?;
        let rival_inliers = self.consistent(&rival, &left_out);
        if rival_inliers.len() < need
            || spread_px(self.pixels, &rival_inliers) < settings.min_spread_px
        {
            return Ok(());
        }
        // A rival that most of the answer's inliers also fit is the same pose seen through
        // noise (the threshold's edge), not a second explanation.
        let shared = self.consistent(&rival, inliers).len();
        if 2 * shared >= inliers.len() {
            return Ok(());
        }
        let (a, b) = (camera_from_world.inverse(), rival.inverse());
        Err(PnpError::Ambiguous {
            inliers: inliers.len(),
            rival_inliers: rival_inliers.len(),
            apart_m: (a.translation.vector - b.translation.vector).norm(),
            apart_deg: a.rotation.angle_to(&b.rotation).to_degrees(),
        })
    }
}

/// Camera-from-world of OpenCV's (rvec, tvec).
fn isometry(rvec: &Mat, tvec: &Mat) -> Result<Isometry3<f64>, PnpError> {
    let read = |m: &Mat| -> Result<Vector3<f64>, PnpError> {
        let v: Vec<f64> = (0..3)
            .map(|i| m.at::<f64>(i).copied())
            .collect::<Result<_, _>>()
            .map_err(cv)?;
        Ok(Vector3::new(v[0], v[1], v[2]))
    };
    Ok(Isometry3::from_parts(
        Translation3::from(read(tvec)?),
        UnitQuaternion::from_rotation_matrix(&Rotation3::new(read(rvec)?)),
    ))
}

/// The pose of `camera` that sees world `points` at `pixels` (index-aligned).
pub fn solve_pnp(
    camera: &PinholeCamera,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
    settings: &PnpSettings,
) -> Result<PnpSolution, PnpError> {
    let need = settings.min_inliers.max(6);
    if points.len() != pixels.len() || points.len() < need {
        return Err(PnpError::TooFewCorrespondences {
            have: points.len().min(pixels.len()),
            need,
        });
    }
    let problem = Problem::new(camera, points, pixels, settings)?;
    let Some((mut rvec, mut tvec, mut inliers)) = problem.ransac(None)? else {
        return Err(PnpError::NoConsensus { inliers: 0, need });
    };
    if inliers.len() < need {
        return Err(PnpError::NoConsensus {
            inliers: inliers.len(),
            need,
        });
    }
    let camera_from_world = problem.refine(&inliers, &mut rvec, &mut tvec)?;
    let world_from_camera = camera_from_world.inverse();
    // The refined pose may take in points RANSAC left out, or drop some: recount.
    let all: Vec<usize> = (0..points.len()).collect();
    inliers = problem.consistent(&camera_from_world, &all);
    if inliers.len() < need {
        return Err(PnpError::NoConsensus {
            inliers: inliers.len(),
            need,
        });
    }
    let spread = spread_px(pixels, &inliers);
    if spread < settings.min_spread_px {
        return Err(PnpError::Degenerate(format!(
            "the {} inliers lie along a line in the image (spread {spread:.1} px < {} px)",
            inliers.len(),
            settings.min_spread_px
        )));
    }
    let covariance = pose_covariance(camera, &world_from_camera, points, pixels, &inliers)
        .ok_or_else(|| {
            PnpError::Degenerate(
                "the pose is not fixed by its inliers (singular normal matrix)".into(),
            )
        })?;
    if settings.ambiguity_ratio > 0.0 {
        problem.check_rival(&camera_from_world, &inliers)?;
    }
    let inlier_residuals = residuals(camera, &camera_from_world, points, pixels, &inliers);
    let rms_px =
        (inlier_residuals.iter().map(|r| r * r).sum::<f64>() / inliers.len() as f64).sqrt();
    Ok(PnpSolution {
        world_from_camera,
        inliers,
        rms_px,
        covariance,
    })
}

/// Position (m) and orientation (deg) standard deviations of a pose covariance: the square
/// roots of the largest eigenvalues of its position and rotation blocks.
pub fn accuracy(covariance: &Matrix6<f64>) -> (f64, f64) {
    let largest = |m: Matrix3<f64>| m.symmetric_eigenvalues().max().max(0.0).sqrt();
    (
        largest(covariance.fixed_view::<3, 3>(0, 0).into()),
        largest(covariance.fixed_view::<3, 3>(3, 3).into()).to_degrees(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A camera, its true pose, world points and their pixels.
    type Scene = (
        PinholeCamera,
        Isometry3<f64>,
        Vec<Point3<f64>>,
        Vec<Point2<f64>>,
    );

    fn scene(n: usize, seed: u64) -> Scene {
        let mut camera = PinholeCamera::ideal(640, 480, 500.0, 502.0, 320.0, 240.0);
        camera.distortion = [-0.1, 0.02, 0.0005, -0.0003, 0.0];
        let world_from_camera = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 1.5),
            UnitQuaternion::from_euler_angles(-1.4, 0.1, 0.3),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut points = Vec::new();
        let mut pixels = Vec::new();
        while points.len() < n {
            let p_cam = Point3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(3.0..9.0),
            );
            if let Some(uv) = camera.project(&p_cam) {
                if uv.x > 0.0 && uv.y > 0.0 && uv.x < 640.0 && uv.y < 480.0 {
                    points.push(world_from_camera * p_cam);
                    pixels.push(uv);
                }
            }
        }
        (camera, world_from_camera, points, pixels)
    }

    #[test]
    fn recovers_the_pose_through_noise_and_outliers() {
        let (camera, truth, points, mut pixels) = scene(200, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for (i, p) in pixels.iter_mut().enumerate() {
            if i % 3 == 0 {
                *p = Point2::new(rng.random_range(0.0..640.0), rng.random_range(0.0..480.0));
            } else {
                p.x += rng.random_range(-0.5..0.5);
                p.y += rng.random_range(-0.5..0.5);
            }
        }
        let s = solve_pnp(&camera, &points, &pixels, &PnpSettings::default()).unwrap();
        let position_error =
            (s.world_from_camera.translation.vector - truth.translation.vector).norm();
        let angle_error = s
            .world_from_camera
            .rotation
            .angle_to(&truth.rotation)
            .to_degrees();
        assert!(position_error < 0.02, "{position_error} m");
        assert!(angle_error < 0.1, "{angle_error}°");
        assert!(
            s.inliers.len() >= 130 && s.inliers.iter().all(|i| i % 3 != 0 || pixels[*i].x >= 0.0)
        );
        assert!(s.rms_px < 0.6, "{}", s.rms_px);
        let (sigma_m, sigma_deg) = accuracy(&s.covariance);
        assert!(sigma_m > 1e-4 && sigma_m < 0.05, "{sigma_m}");
        assert!(sigma_deg > 1e-4 && sigma_deg < 0.5, "{sigma_deg}");
    }

    #[test]
    fn refuses_what_cannot_be_localized() {
        let (camera, _, points, pixels) = scene(40, 4);
        assert!(matches!(
            solve_pnp(&camera, &points[..5], &pixels[..5], &PnpSettings::default()),
            Err(PnpError::TooFewCorrespondences { have: 5, .. })
        ));
        // Pure noise: no consensus.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let noise: Vec<Point2<f64>> = (0..40)
            .map(|_| Point2::new(rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)))
            .collect();
        assert!(matches!(
            solve_pnp(&camera, &points, &noise, &PnpSettings::default()),
            Err(PnpError::NoConsensus { .. }) | Err(PnpError::Degenerate(_))
        ));
        // Points seen along one image row: degenerate.
        let row: Vec<Point2<f64>> = (0..40)
            .map(|i| Point2::new(20.0 + i as f64 * 15.0, 240.0))
            .collect();
        let line_points: Vec<Point3<f64>> = row
            .iter()
            .enumerate()
            .map(|(i, uv)| {
                let r = camera.ray(uv);
                Point3::from(r * (4.0 + (i % 5) as f64))
            })
            .collect();
        let err = solve_pnp(&camera, &line_points, &row, &PnpSettings::default()).unwrap_err();
        assert!(
            matches!(err, PnpError::Degenerate(_) | PnpError::NoConsensus { .. }),
            "{err}"
        );
    }

    /// A hall whose two halves look alike: `rival` of the `n` matches go to the twin of the
    /// point the camera sees (the point turned 180° about a vertical axis through the hall's
    /// middle), the rest to the point itself.
    fn twin_walls(n: usize, rival: usize) -> (Scene, Isometry3<f64>) {
        let (camera, truth, points, pixels) = scene(n, 5);
        let turn = Isometry3::from_parts(
            Translation3::new(8.0, 3.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
        ) * Isometry3::translation(-4.0, -1.5, 0.0);
        let points = points
            .iter()
            .enumerate()
            .map(|(i, p)| if i < rival { turn * p } else { *p })
            .collect();
        ((camera, truth, points, pixels), turn * truth)
    }

    #[test]
    fn a_view_two_identical_walls_explain_is_refused_as_ambiguous() {
        // 60 matches on the wall in view, 45 on its twin across the hall: 0.75 of the answer.
        let ((camera, truth, points, pixels), twin_pose) = twin_walls(105, 45);
        let err = solve_pnp(&camera, &points, &pixels, &PnpSettings::default()).unwrap_err();
        let PnpError::Ambiguous {
            inliers,
            rival_inliers,
            apart_m,
            apart_deg,
        } = err
        else {
            panic!("{err}");
        };
        assert_eq!((inliers, rival_inliers), (60, 45));
        let expected_m = (truth.translation.vector - twin_pose.translation.vector).norm();
        assert!((apart_m - expected_m).abs() < 0.01, "{apart_m} m");
        assert!((apart_deg - 180.0).abs() < 0.1, "{apart_deg}°");
        // With the check off, the larger consensus wins, as RANSAC alone gives it.
        let off = PnpSettings {
            ambiguity_ratio: 0.0,
            ..PnpSettings::default()
        };
        let s = solve_pnp(&camera, &points, &pixels, &off).unwrap();
        assert!((s.world_from_camera.translation.vector - truth.translation.vector).norm() < 1e-6);
        assert_eq!(s.inliers.len(), 60);
    }

    #[test]
    fn a_rival_well_below_the_answers_support_does_not_refuse_it() {
        // 100 on the wall in view, 20 on the twin: a fifth, below half.
        let ((camera, truth, points, pixels), _) = twin_walls(120, 20);
        let s = solve_pnp(&camera, &points, &pixels, &PnpSettings::default()).unwrap();
        assert!((s.world_from_camera.translation.vector - truth.translation.vector).norm() < 1e-6);
        assert_eq!(s.inliers.len(), 100);
    }
}
