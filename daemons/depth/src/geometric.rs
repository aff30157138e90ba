//! The geometric backend: per tracked box, the ground-contact depth, the event↔RGB plane
//! sweep and the static-map foot line (`evsbox_vision::depth`), fused by inverse variance.
//!
//! Owns: which pixels feed each source and when a source is not applicable (feet cut off by
//! the image border, too few events). Never: feature extraction or IPC.

use nalgebra::{Isometry3, Point2, Point3};

use evsbox_vision::calibration::CalibrationSet;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::depth::{
    fuse, ground_contact, row_above, static_map_contact, stereo_sweep, AbsDifference,
    DepthEstimate, SweepSettings,
};

/// Knobs of the geometric backend (`[depth]` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometricSettings {
    /// Height of the floor in the map frame, m.
    pub floor_z_m: f64,
    /// Uncertainty of a box's bottom edge, px.
    pub box_edge_sigma_px: f64,
    /// Run the event↔RGB plane sweep.
    pub stereo: bool,
    /// Plane sweep settings.
    pub sweep: SweepSettings,
    /// Half height of the foot-line band for static-map points, as a share of the box height.
    pub foot_band: f64,
    /// Tallest object expected, m: above the top of an object this tall standing at the
    /// contact point, a box holds something else (a person further back merged into the
    /// blob), whose features must not take this depth.
    pub max_object_height_m: f64,
}

impl Default for GeometricSettings {
    fn default() -> Self {
        Self {
            floor_z_m: 0.0,
            box_edge_sigma_px: 1.5,
            stereo: true,
            sweep: SweepSettings::default(),
            foot_band: 0.06,
            max_object_height_m: 2.1,
        }
    }
}

/// The per-box depth and what it was made of.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxDepth {
    /// The fused depth.
    pub fused: DepthEstimate,
    /// Each source that gave an estimate.
    pub parts: Vec<DepthEstimate>,
    /// Event-image row above which the box holds no part of this object (from the ground
    /// contact and the tallest object expected); None when unknown.
    pub top_row: Option<f64>,
}

/// What one frame offers for the depth of its boxes.
pub struct FrameView<'a> {
    /// Event camera model of the event planes (ideal when they were undistorted).
    pub event_camera: &'a PinholeCamera,
    /// RGB camera model of the RGB plane (scaled to its size).
    pub rgb_camera: &'a PinholeCamera,
    /// Event counts, row-major.
    pub counts: &'a [u16],
    /// |I_t − I_{t−1}| of the RGB plane, when the previous frame is known.
    pub rgb_change: Option<AbsDifference<'a>>,
    /// Every tracked box of the frame `[x, y, w, h]`: a box whose bottom lies inside a nearer
    /// one has its feet hidden ([`feet_hidden`]).
    pub boxes: &'a [[f32; 4]],
}

/// Whether the bottom edge of `bbox` lies inside `other`, a box reaching lower in the image
/// (nearer, for a box looking down at the floor) over at least half its width: the feet are
/// behind that person, and the bottom edge is not where this one stands.
pub fn feet_hidden(bbox: &[f32; 4], other: &[f32; 4]) -> bool {
    let [x, y, w, h] = *bbox;
    let [ox, oy, ow, oh] = *other;
    let bottom = y + h;
    let overlap = (x + w).min(ox + ow) - x.max(ox);
    oy + oh > bottom + 1.0 && oy <= bottom + 1.0 && overlap >= 0.5 * w
}

/// Geometric depth for one box calibration.
pub struct GeometricDepth {
    settings: GeometricSettings,
    world_from_event: Isometry3<f64>,
    rgb_from_event: Isometry3<f64>,
    static_points_world: Vec<Point3<f64>>,
    /// Static points in the event camera: (pixel, z), for the camera model they were made for.
    projected: Option<(PinholeCamera, ProjectedPoints)>,
}

/// Map points as the event camera sees them: pixel and depth z.
type ProjectedPoints = Vec<(Point2<f64>, f64)>;

/// Most samples the plane sweep takes from one box.
const MAX_SWEEP_SAMPLES: usize = 800;

impl GeometricDepth {
    /// A backend for `calibration`, with the static map's points (world frame; empty when no
    /// map is configured).
    pub fn new(
        calibration: &CalibrationSet,
        static_points_world: Vec<Point3<f64>>,
        settings: GeometricSettings,
    ) -> Self {
        Self {
            settings,
            world_from_event: calibration.world_from_event,
            rgb_from_event: calibration.event_from_rgb.inverse(),
            static_points_world,
            projected: None,
        }
    }

    /// Static map points known to the backend.
    pub fn static_points(&self) -> usize {
        self.static_points_world.len()
    }

    fn projected_static(&mut self, camera: &PinholeCamera) -> &[(Point2<f64>, f64)] {
        if self.projected.as_ref().is_none_or(|(c, _)| c != camera) {
            let event_from_world = self.world_from_event.inverse();
            let points = self
                .static_points_world
                .iter()
                .filter_map(|p| {
                    let q = event_from_world * p;
                    let uv = camera.project(&q)?;
                    let inside = uv.x >= 0.0
                        && uv.y >= 0.0
                        && uv.x < camera.width as f64
                        && uv.y < camera.height as f64;
                    inside.then_some((uv, q.z))
                })
                .collect();
            self.projected = Some((*camera, points));
        }
        self.projected
            .as_ref()
            .map(|(_, p)| p.as_slice())
            .unwrap_or(&[])
    }

    /// Depth of the object in box `[x, y, w, h]` (event image pixels).
    pub fn estimate(&mut self, bbox: [f32; 4], frame: &FrameView<'_>) -> Option<BoxDepth> {
        let bbox_f32 = bbox;
        let [x, y, w, h] = bbox.map(|v| v as f64);
        let camera = frame.event_camera;
        let (width, height) = (camera.width as usize, camera.height as usize);
        let mut parts = Vec::new();
        let mut top_row = None;
        let bottom = y + h;
        // Feet cut off by the image border, or behind a nearer person: the bottom edge is not
        // where the object stands.
        let feet_visible = bottom < height as f64 - 1.5
            && !frame
                .boxes
                .iter()
                .any(|other| feet_hidden(&bbox_f32, other));
        if feet_visible {
            let foot = Point2::new(x + w / 2.0, bottom - 0.5);
            if let Some(e) = ground_contact(
                camera,
                &self.world_from_event,
                foot,
                self.settings.floor_z_m,
                self.settings.box_edge_sigma_px,
            ) {
                let ray = camera.ray(&foot);
                let contact = self.world_from_event * Point3::from(ray / ray.z * e.depth_m);
                top_row = row_above(
                    camera,
                    &self.world_from_event,
                    contact,
                    self.settings.max_object_height_m,
                    foot.y,
                );
                parts.push(e);
            }
            let band = (h * self.settings.foot_band).max(2.0);
            if let Some(e) =
                static_map_contact(self.projected_static(camera), x, x + w, bottom, band)
            {
                parts.push(e);
            }
        }
        // The sweep runs only where it can add information: when the ground contact is
        // missing, or less certain than one pixel of disparity at its depth (objects close to
        // the box; beyond a few metres the cameras' few-cm baseline cannot compete).
        let stereo_useful = parts.first().is_none_or(|ground| {
            let baseline = self.rgb_from_event.translation.vector.norm().max(1e-6);
            let floor = ground.depth_m * ground.depth_m * self.settings.sweep.disparity_sigma_px
                / (camera.fx * baseline);
            ground.sigma_m > floor
        });
        if self.settings.stereo && stereo_useful && frame.counts.len() == width * height {
            if let Some(change) = &frame.rgb_change {
                let (x0, y0) = (x.max(0.0) as usize, y.max(0.0) as usize);
                let (x1, y1) = (
                    ((x + w) as usize).min(width),
                    ((y + h) as usize).min(height),
                );
                let area = (x1.saturating_sub(x0)) * (y1.saturating_sub(y0));
                let step = ((area as f64 / MAX_SWEEP_SAMPLES as f64).sqrt().ceil() as usize).max(1);
                let mut samples = Vec::new();
                for v in (y0..y1).step_by(step) {
                    for u in (x0..x1).step_by(step) {
                        samples.push((
                            Point2::new(u as f64, v as f64),
                            frame.counts[v * width + u] as f32,
                        ));
                    }
                }
                if let Some(e) = stereo_sweep(
                    camera,
                    frame.rgb_camera,
                    &self.rgb_from_event,
                    &samples,
                    change,
                    &self.settings.sweep,
                ) {
                    parts.push(e);
                }
            }
        }
        let fused = fuse(&parts)?;
        Some(BoxDepth {
            fused,
            parts,
            top_row,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feet_behind_a_nearer_box_are_hidden() {
        let far = [100.0, 70.0, 12.0, 30.0];
        // A near person whose box starts above the far one's bottom and reaches lower.
        assert!(feet_hidden(&far, &[98.0, 95.0, 16.0, 55.0]));
        // Beside it, or entirely below with a gap, or higher up: the feet show.
        assert!(!feet_hidden(&far, &[130.0, 95.0, 16.0, 55.0]));
        assert!(!feet_hidden(&far, &[98.0, 110.0, 16.0, 40.0]));
        assert!(!feet_hidden(&far, &[98.0, 60.0, 16.0, 35.0]));
        // Overlapping only a quarter of its width.
        assert!(!feet_hidden(&far, &[109.0, 95.0, 16.0, 55.0]));
    }
}
