//! `evsbox eval --crossview`: the envelope of cross-view matching, measured before any claim
//! (issue #21). For every dynamic point in view of a query's *true* pose it records the angle
//! between the box's and the phone's viewing rays of the point and the scale ratio (how many
//! phone pixels a metre at the point covers, over how many box pixels), and whether the
//! optimizer's guided search, given that true pose, finds the point in the phone's image:
//! the descriptor search inside each window (`window`) and, where installed, LighterGlue
//! (`lighterglue`). A perfect P_s is the best case: a point not found here is not found in
//! service.
//!
//! Owns: the binning and the table. Never: the search itself (the optimizer's `guided`
//! module runs it, as the daemon does).

use nalgebra::{Isometry3, Point3};
use serde::Serialize;

use evsbox_optimizer::guided::{glued_matches, guided_matches, GuidedSettings};
use evsbox_optimizer::localize::LayerPoints;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{DescriptorKind, FeatureError, Features};
use evsbox_vision::lighterglue::LighterGlueMatcher;

/// Bin edges of the angle between the two viewing rays, degrees.
pub const ANGLE_EDGES_DEG: [f64; 6] = [0.0, 20.0, 40.0, 60.0, 90.0, 180.01];
/// Bin edges of the scale ratio (phone px per metre / box px per metre).
pub const SCALE_EDGES: [f64; 6] = [0.0, 0.5, 1.0, 2.0, 4.0, f64::INFINITY];

/// Counts of one bin.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct BinCounts {
    /// Dynamic points in view of the true pose.
    pub in_view: usize,
    /// Found by the descriptor search inside the windows.
    pub window: usize,
    /// Found by LighterGlue (None where it did not run).
    pub lighterglue: Option<usize>,
}

impl BinCounts {
    fn add(&mut self, window: bool, glue: Option<bool>) {
        self.in_view += 1;
        self.window += usize::from(window);
        if let Some(found) = glue {
            *self.lighterglue.get_or_insert(0) += usize::from(found);
        }
    }
}

/// The envelope over every query evaluated.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Envelope {
    /// Queries that had at least one dynamic point in view.
    pub queries: usize,
    /// By angle between the viewing rays ([`ANGLE_EDGES_DEG`]).
    pub by_angle: [BinCounts; 5],
    /// By scale ratio ([`SCALE_EDGES`]).
    pub by_scale: [BinCounts; 5],
}

fn bin(edges: &[f64; 6], value: f64) -> usize {
    (0..5)
        .find(|&i| value >= edges[i] && value < edges[i + 1])
        .unwrap_or(4)
}

/// Angle between the rays from `a` and from `b` to `point`, degrees.
pub fn ray_angle_deg(a: &Point3<f64>, b: &Point3<f64>, point: &Point3<f64>) -> f64 {
    let (ra, rb) = ((point - a).normalize(), (point - b).normalize());
    ra.dot(&rb).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Indices of the points of `layer` in front of `camera` at `world_from_camera` (beyond
/// 0.1 m) that project inside its image.
pub fn points_in_view(
    layer: &LayerPoints,
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
) -> Vec<usize> {
    let camera_from_world = world_from_camera.inverse();
    (0..layer.len())
        .filter(|&t| {
            let c = camera_from_world * layer.positions[t];
            c.z > 0.1
                && camera.project(&c).is_some_and(|u| {
                    u.x >= 0.0
                        && u.y >= 0.0
                        && u.x < camera.width as f64
                        && u.y < camera.height as f64
                })
        })
        .collect()
}

impl Envelope {
    /// Adds one query: `layer` at its time, `features` of its image, `camera` and its true
    /// pose; the box's RGB camera `box_camera` at `world_from_box`.
    #[allow(clippy::too_many_arguments)] // one query's geometry; a struct would only rename it
    pub fn add_query(
        &mut self,
        layer: &LayerPoints,
        features: &Features,
        camera: &PinholeCamera,
        world_from_camera: &Isometry3<f64>,
        box_camera: &PinholeCamera,
        world_from_box: &Isometry3<f64>,
        glue: Option<&mut LighterGlueMatcher>,
    ) -> Result<(), FeatureError> {
        let in_view = points_in_view(layer, camera, world_from_camera);
        if in_view.is_empty() {
            return Ok(());
        }
        self.queries += 1;
        let keypoints: Vec<_> = features
            .keypoints
            .iter()
            .map(|k| nalgebra::Point2::new(k.x as f64, k.y as f64))
            .collect();
        let settings = GuidedSettings::default();
        let found = |pairs: Vec<(u32, u32)>| {
            let mut found = vec![false; layer.len()];
            for (_, t) in pairs {
                found[t as usize] = true;
            }
            found
        };
        let window = found(guided_matches(
            camera,
            world_from_camera,
            &keypoints,
            &features.descriptors,
            layer,
            &settings,
        ));
        // LighterGlue reads XFeat descriptors only: on an ORB layer it did not run.
        let glue = glue.filter(|_| layer.descriptors.kind == DescriptorKind::XFeat);
        let glued = match glue {
            Some(glue) => Some(found(glued_matches(
                camera,
                world_from_camera,
                &keypoints,
                &features.descriptors,
                layer,
                &settings,
                glue,
            )?)),
            None => None,
        };
        let phone_centre = Point3::from(world_from_camera.translation.vector);
        let box_centre = Point3::from(world_from_box.translation.vector);
        for t in in_view {
            let p = layer.positions[t];
            let angle = ray_angle_deg(&box_centre, &phone_centre, &p);
            // Pixels per metre at the point: f / distance, in each camera.
            let phone_px = camera.fx / (p - phone_centre).norm().max(1e-3);
            let box_px = box_camera.fx / (p - box_centre).norm().max(1e-3);
            let glue_found = glued.as_ref().map(|g| g[t]);
            self.by_angle[bin(&ANGLE_EDGES_DEG, angle)].add(window[t], glue_found);
            self.by_scale[bin(&SCALE_EDGES, phone_px / box_px)].add(window[t], glue_found);
        }
        Ok(())
    }

    /// The two tables, for a terminal.
    pub fn render(&self) -> String {
        let rate = |found: usize, of: usize| {
            if of == 0 {
                "—".to_string()
            } else {
                format!("{found} ({:.1} %)", 100.0 * found as f64 / of as f64)
            }
        };
        let mut out = format!(
            "cross-view envelope over {} queries with dynamic points in view (true pose, guided search)\n",
            self.queries
        );
        let mut table = |title: &str, label: &dyn Fn(usize) -> String, bins: &[BinCounts; 5]| {
            out += &format!(
                "{title:<18} {:>9} {:>18} {:>18}\n",
                "in view", "window", "lighterglue"
            );
            for (i, b) in bins.iter().enumerate() {
                out += &format!(
                    "{:<18} {:>9} {:>18} {:>18}\n",
                    label(i),
                    b.in_view,
                    rate(b.window, b.in_view),
                    match b.lighterglue {
                        Some(g) => rate(g, b.in_view),
                        None if b.in_view == 0 => "—".into(),
                        None => "not run".into(),
                    }
                );
            }
        };
        let angle = |i: usize| {
            format!(
                "{:.0}–{:.0}°",
                ANGLE_EDGES_DEG[i],
                ANGLE_EDGES_DEG[i + 1].min(180.0)
            )
        };
        let scale = |i: usize| {
            if SCALE_EDGES[i + 1].is_finite() {
                format!("{}–{}×", SCALE_EDGES[i], SCALE_EDGES[i + 1])
            } else {
                format!("≥ {}×", SCALE_EDGES[i])
            }
        };
        table("ray angle", &angle, &self.by_angle);
        table("scale phone/box", &scale, &self.by_scale);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_and_angles() {
        assert_eq!(bin(&ANGLE_EDGES_DEG, 0.0), 0);
        assert_eq!(bin(&ANGLE_EDGES_DEG, 39.9), 1);
        assert_eq!(bin(&ANGLE_EDGES_DEG, 180.0), 4);
        assert_eq!(bin(&SCALE_EDGES, 0.7), 1);
        assert_eq!(bin(&SCALE_EDGES, 12.0), 4);
        let o = Point3::origin();
        let a = ray_angle_deg(
            &Point3::new(-1.0, 0.0, 0.0),
            &Point3::new(0.0, -1.0, 0.0),
            &o,
        );
        assert!((a - 90.0).abs() < 1e-9, "{a}");
        assert!(
            ray_angle_deg(
                &Point3::new(0.0, 0.0, -2.0),
                &Point3::new(0.0, 0.0, -1.0),
                &o
            ) < 1e-9
        );
    }

    #[test]
    fn counts_add_up_and_lighterglue_is_marked_when_not_run() {
        let mut b = BinCounts::default();
        b.add(true, None);
        b.add(false, None);
        assert_eq!((b.in_view, b.window, b.lighterglue), (2, 1, None));
        b.add(true, Some(true));
        assert_eq!(b.lighterglue, Some(1));
        let e = Envelope {
            queries: 1,
            by_angle: [
                b,
                BinCounts::default(),
                BinCounts::default(),
                BinCounts::default(),
                BinCounts::default(),
            ],
            by_scale: Default::default(),
        };
        let text = e.render();
        assert!(
            text.contains("0–20°") && text.contains("2 (66.7 %)"),
            "{text}"
        );
        assert!(text.contains("≥ 4×"), "{text}");
    }
}
