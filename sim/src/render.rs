//! CPU ray caster for the stationary box cameras and the phone: exact ray–box intersection,
//! Lambertian shading, optional supersampling, and tile culling so that a pixel tests only the
//! boxes whose image footprint covers its tile. The stationary cameras render the static venue
//! once into a [`Layer`] and then only the tiles that moving people touch.
//!
//! Owns: images, depth and object-id buffers. Never: camera noise or quantization (see
//! `exposure.rs`).

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use rayon::prelude::*;

use evsbox_vision::camera::PinholeCamera;

use crate::lighting::Lighting;
use crate::solid::Solid;

/// Tile side, px.
pub const TILE: usize = 16;
/// Object id of a pixel that sees nothing.
pub const NO_OBJECT: u32 = u32::MAX;

/// The viewing rays of one camera (intrinsics and distortion), computed once.
pub struct Rays {
    /// Intrinsics.
    pub camera: PinholeCamera,
    /// Samples per pixel along each axis.
    pub supersample: usize,
    /// Unit rays in the camera frame, `supersample²` per pixel, pixel-major.
    pub(crate) dirs: Vec<Vector3<f64>>,
    tiles_x: usize,
    tiles_y: usize,
    /// Bounds of the tile's rays on the z = 1 plane: min x, min y, max x, max y.
    tile_bounds: Vec<[f64; 4]>,
}

impl Rays {
    /// Rays of `camera` with `supersample`² samples per pixel (pixel centres at integer
    /// coordinates, the OpenCV convention).
    pub fn new(camera: PinholeCamera, supersample: usize) -> Self {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let ss = supersample.max(1);
        let mut dirs = Vec::with_capacity(w * h * ss * ss);
        for y in 0..h {
            for x in 0..w {
                for sy in 0..ss {
                    for sx in 0..ss {
                        let u = x as f64 - 0.5 + (sx as f64 + 0.5) / ss as f64;
                        let v = y as f64 - 0.5 + (sy as f64 + 0.5) / ss as f64;
                        dirs.push(camera.ray(&Point2::new(u, v)));
                    }
                }
            }
        }
        let (tiles_x, tiles_y) = (w.div_ceil(TILE), h.div_ceil(TILE));
        let mut tile_bounds = vec![[f64::MAX, f64::MAX, f64::MIN, f64::MIN]; tiles_x * tiles_y];
        for y in 0..h {
            for x in 0..w {
                let b = &mut tile_bounds[(y / TILE) * tiles_x + x / TILE];
                for d in &dirs[(y * w + x) * ss * ss..(y * w + x + 1) * ss * ss] {
                    let (px, py) = (d.x / d.z, d.y / d.z);
                    b[0] = b[0].min(px);
                    b[1] = b[1].min(py);
                    b[2] = b[2].max(px);
                    b[3] = b[3].max(py);
                }
            }
        }
        Self {
            camera,
            supersample: ss,
            dirs,
            tiles_x,
            tiles_y,
            tile_bounds,
        }
    }

    /// Number of tiles.
    pub fn tile_count(&self) -> usize {
        self.tiles_x * self.tiles_y
    }

    fn width(&self) -> usize {
        self.camera.width as usize
    }

    fn height(&self) -> usize {
        self.camera.height as usize
    }

    /// Tiles that `solid` may cover when seen from `camera_from_world` (conservative).
    pub fn tiles_of(
        &self,
        camera_from_world: &Isometry3<f64>,
        solid: &Solid,
        out: &mut Vec<usize>,
    ) {
        let mut bounds = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        let mut in_front = 0;
        for corner in solid.corners() {
            let p = camera_from_world * corner;
            if p.z <= 1e-3 {
                continue;
            }
            in_front += 1;
            let (x, y) = (p.x / p.z, p.y / p.z);
            bounds = [
                bounds[0].min(x),
                bounds[1].min(y),
                bounds[2].max(x),
                bounds[3].max(y),
            ];
        }
        if in_front == 0 {
            return;
        }
        let straddles = in_front < 8;
        for (i, b) in self.tile_bounds.iter().enumerate() {
            if straddles
                || (b[0] <= bounds[2]
                    && b[2] >= bounds[0]
                    && b[1] <= bounds[3]
                    && b[3] >= bounds[1])
            {
                out.push(i);
            }
        }
    }

    /// Pixels of tile `tile`, as (x, y).
    pub fn tile_pixels(&self, tile: usize) -> impl Iterator<Item = (usize, usize)> {
        let (tx, ty) = (tile % self.tiles_x, tile / self.tiles_x);
        let (w, h) = (self.width(), self.height());
        let xs = tx * TILE..((tx + 1) * TILE).min(w);
        let ys = ty * TILE..((ty + 1) * TILE).min(h);
        ys.flat_map(move |y| xs.clone().map(move |x| (x, y)))
    }
}

/// A rendered image with per-pixel depth along the ray and object id (of the centre sample).
#[derive(Debug, Clone)]
pub struct Layer {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Linear RGB radiance.
    pub radiance: Vec<[f32; 3]>,
    /// Distance to the surface along the first sample's ray, m (∞ for nothing).
    pub depth: Vec<f32>,
    /// Id of the solid seen by the first sample, or [`NO_OBJECT`].
    pub object: Vec<u32>,
}

/// A camera pose and the scene it sees.
pub struct Shot<'a> {
    /// The camera's rays.
    pub rays: &'a Rays,
    /// Pose, world from camera.
    pub world_from_camera: Isometry3<f64>,
    /// Everything in the scene.
    pub solids: &'a [Solid],
    /// Light.
    pub lighting: &'a Lighting,
}

struct Candidates {
    per_tile: Vec<Vec<u32>>,
}

fn candidates(rays: &Rays, camera_from_world: &Isometry3<f64>, solids: &[Solid]) -> Candidates {
    let mut per_tile = vec![Vec::new(); rays.tile_count()];
    let mut tiles = Vec::new();
    for (i, solid) in solids.iter().enumerate() {
        tiles.clear();
        rays.tiles_of(camera_from_world, solid, &mut tiles);
        for &t in &tiles {
            per_tile[t].push(i as u32);
        }
    }
    Candidates { per_tile }
}

/// Nearest hit among the solids `which` yields (indices into `solids`) along a world ray;
/// (radiance, t, object id).
fn trace(
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    solids: &[Solid],
    which: impl Iterator<Item = usize>,
    lighting: &Lighting,
    t_max: f64,
) -> Option<([f32; 3], f64, u32)> {
    let mut best: Option<(crate::solid::Hit, usize)> = None;
    let mut limit = t_max;
    for i in which {
        if let Some(hit) = solids[i].intersect(origin, dir, 1e-4, limit) {
            limit = hit.t;
            best = Some((hit, i));
        }
    }
    best.map(|(hit, i)| {
        let solid = &solids[i];
        let albedo = solid.texture.albedo(hit.uv[0], hit.uv[1]);
        let point = origin + dir * hit.t;
        (lighting.shade(albedo, &point, &hit.normal), hit.t, solid.id)
    })
}

/// Radiance, depth and object id of one pixel.
type PixelSample = ([f32; 3], f32, u32);

/// Renders every pixel of `shot`.
pub fn render(shot: &Shot<'_>) -> Layer {
    let rays = shot.rays;
    let (w, h, ss2) = (
        rays.width(),
        rays.height(),
        rays.supersample * rays.supersample,
    );
    let camera_from_world = shot.world_from_camera.inverse();
    let cand = candidates(rays, &camera_from_world, shot.solids);
    let origin = Point3::from(shot.world_from_camera.translation.vector);
    let rotation = shot.world_from_camera.rotation;
    let mut layer = Layer {
        width: w,
        height: h,
        radiance: vec![[0.0; 3]; w * h],
        depth: vec![f32::INFINITY; w * h],
        object: vec![NO_OBJECT; w * h],
    };
    let rows: Vec<(usize, Vec<PixelSample>)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let row = (0..w)
                .map(|x| {
                    let which = &cand.per_tile[(y / TILE) * rays.tiles_x + x / TILE];
                    let mut sum = [0.0f32; 3];
                    let (mut depth, mut object) = (f32::INFINITY, NO_OBJECT);
                    for s in 0..ss2 {
                        let dir = rotation * rays.dirs[(y * w + x) * ss2 + s];
                        if let Some((rgb, t, id)) = trace(
                            &origin,
                            &dir,
                            shot.solids,
                            which.iter().map(|&i| i as usize),
                            shot.lighting,
                            f64::MAX,
                        ) {
                            for c in 0..3 {
                                sum[c] += rgb[c];
                            }
                            if s == 0 {
                                depth = t as f32;
                                object = id;
                            }
                        }
                    }
                    let k = 1.0 / ss2 as f32;
                    ([sum[0] * k, sum[1] * k, sum[2] * k], depth, object)
                })
                .collect();
            (y, row)
        })
        .collect();
    for (y, row) in rows {
        for (x, (rgb, depth, object)) in row.into_iter().enumerate() {
            layer.radiance[y * w + x] = rgb;
            layer.depth[y * w + x] = depth;
            layer.object[y * w + x] = object;
        }
    }
    layer
}

/// Moving solids in front of a pre-rendered static `base`, for a stationary camera.
pub struct Overlay<'a> {
    /// Rays of the stationary camera (one sample per pixel).
    pub rays: &'a Rays,
    /// Its pose.
    pub world_from_camera: Isometry3<f64>,
    /// The static venue as that camera sees it.
    pub base: &'a Layer,
    /// Light.
    pub lighting: &'a Lighting,
}

/// Moving solids placed in a stationary camera's view: which of them may cover each tile, so
/// that a pixel tests only the few that can hide it (a person is six boxes: testing every
/// part of every person at every pixel made the simulator 2.6× slower).
pub struct MoversInView<'m> {
    solids: &'m [Solid],
    per_tile: Vec<Vec<u32>>,
    tiles: Vec<usize>,
}

impl MoversInView<'_> {
    /// Tiles that any of the movers may cover, ascending.
    pub fn tiles(&self) -> &[usize] {
        &self.tiles
    }

    /// The movers.
    pub fn solids(&self) -> &[Solid] {
        self.solids
    }
}

impl Overlay<'_> {
    /// Places `movers` in this camera's view.
    pub fn place<'m>(&self, movers: &'m [Solid]) -> MoversInView<'m> {
        let camera_from_world = self.world_from_camera.inverse();
        let Candidates { per_tile } = candidates(self.rays, &camera_from_world, movers);
        let tiles = (0..per_tile.len())
            .filter(|&t| !per_tile[t].is_empty())
            .collect();
        MoversInView {
            solids: movers,
            per_tile,
            tiles,
        }
    }

    /// Pixel `(x, y)` with `movers` in front of the base: (radiance, object id).
    pub fn pixel(&self, x: usize, y: usize, movers: &MoversInView<'_>) -> ([f32; 3], u32) {
        let i = y * self.base.width + x;
        let ss2 = self.rays.supersample * self.rays.supersample;
        let dir = self.world_from_camera.rotation * self.rays.dirs[i * ss2];
        let origin = Point3::from(self.world_from_camera.translation.vector);
        let which = &movers.per_tile[(y / TILE) * self.rays.tiles_x + x / TILE];
        match trace(
            &origin,
            &dir,
            movers.solids,
            which.iter().map(|&k| k as usize),
            self.lighting,
            self.base.depth[i] as f64,
        ) {
            Some((rgb, _, id)) => (rgb, id),
            None => (self.base.radiance[i], self.base.object[i]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::LightingKind;
    use crate::solid::SolidKind;
    use crate::texture::Texture;
    use nalgebra::{Rotation3, Translation3, UnitQuaternion};

    fn flat_light() -> Lighting {
        Lighting {
            kind: LightingKind::Day,
            ambient: 1.0,
            sun_direction: [0.0, 0.0, 1.0],
            sun: 0.0,
            tint: [1.0; 3],
            lamps: vec![],
        }
    }

    #[test]
    fn box_corner_lands_where_the_camera_model_projects_it() {
        let camera = PinholeCamera {
            distortion: [-0.08, 0.01, 0.0005, -0.0003, 0.0],
            ..PinholeCamera::ideal(160, 120, 100.0, 100.0, 79.5, 59.5)
        };
        let rays = Rays::new(camera, 1);
        // Camera at the origin looking along world +x (OpenCV axes: z forward, y down).
        let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::from_rotation_matrix(&r),
        );
        let solid = Solid {
            id: 7,
            kind: SolidKind::Furniture,
            center: [3.0, 0.3, 0.2],
            half_extents: [0.2, 0.4, 0.3],
            yaw_rad: 0.0,
            texture: Texture::plain([0.5; 3]),
        };
        let lighting = flat_light();
        let layer = render(&Shot {
            rays: &rays,
            world_from_camera: pose,
            solids: std::slice::from_ref(&solid),
            lighting: &lighting,
        });
        // The near face spans y ∈ [−0.1, 0.7], z ∈ [−0.1, 0.5] at x = 2.8: its projected
        // outline must be exactly where PinholeCamera::project puts the corners (±1 px).
        let cam_from_world = pose.inverse();
        let mut expected = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        for c in solid.corners() {
            if (c.x - 2.8).abs() < 1e-9 {
                let uv = camera.project(&(cam_from_world * c)).unwrap();
                expected = [
                    expected[0].min(uv.x),
                    expected[1].min(uv.y),
                    expected[2].max(uv.x),
                    expected[3].max(uv.y),
                ];
            }
        }
        let mut seen = [usize::MAX, usize::MAX, 0, 0];
        for y in 0..120 {
            for x in 0..160 {
                if layer.object[y * 160 + x] == 7 {
                    seen = [
                        seen[0].min(x),
                        seen[1].min(y),
                        seen[2].max(x),
                        seen[3].max(y),
                    ];
                }
            }
        }
        for k in 0..4 {
            assert!(
                (seen[k] as f64 - expected[k]).abs() <= 1.0,
                "bound {k}: rendered {} vs projected {}",
                seen[k],
                expected[k]
            );
        }
        assert!(
            (layer.depth[60 * 160 + 70] - 2.8 / rays.dirs[60 * 160 + 70].z as f32).abs() < 1e-3
        );
    }
}
