//! Light in the venue: an ambient term, a daylight direction through the roof and ceiling lamps
//! with inverse-square fall-off. Night is lamps only: dimmer, warmer and with strong shading
//! gradients, which is what makes night queries hard for matching.
//!
//! Owns: Lambertian shading. Never: shadows (the venue has no occluder that needs them for
//! features to be stable; people are lit like the rest).

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::texture::Albedo;

/// Day or night.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightingKind {
    /// Daylight through the roof plus lamps.
    Day,
    /// Lamps only.
    Night,
}

/// A ceiling lamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lamp {
    /// Position, world frame, m.
    pub position: [f64; 3],
    /// Irradiance at 1 m, relative.
    pub power: f32,
}

/// The lighting of one session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Day or night.
    pub kind: LightingKind,
    /// Uniform term.
    pub ambient: f32,
    /// Unit direction towards the daylight source.
    pub sun_direction: [f64; 3],
    /// Daylight irradiance (0 at night).
    pub sun: f32,
    /// Colour of the light.
    pub tint: [f32; 3],
    /// Ceiling lamps.
    pub lamps: Vec<Lamp>,
}

impl Lighting {
    /// Radiance leaving a surface of `albedo` at `point` with outward `normal`.
    pub fn shade(&self, albedo: Albedo, point: &Point3<f64>, normal: &Vector3<f64>) -> [f32; 3] {
        let sun = Vector3::from(self.sun_direction);
        let mut irradiance = self.ambient + self.sun * normal.dot(&sun).max(0.0) as f32;
        for lamp in &self.lamps {
            let to_lamp = Point3::from(lamp.position) - point;
            let d2 = to_lamp.norm_squared().max(0.25);
            let cos = (normal.dot(&to_lamp) / d2.sqrt()).max(0.0);
            irradiance += lamp.power * (cos / d2) as f32;
        }
        [
            albedo[0] * irradiance * self.tint[0],
            albedo[1] * irradiance * self.tint[1],
            albedo[2] * irradiance * self.tint[2],
        ]
    }
}

/// Luminance (Rec. 709 weights) of linear RGB: what the monochrome event sensor integrates.
pub fn luminance(rgb: [f32; 3]) -> f32 {
    0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]
}
