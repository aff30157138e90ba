//! Undistortion by lookup: for each pixel of the ideal (distortion-free) camera with the same
//! intrinsics, the nearest pixel of the distorted image. Nearest, not interpolated, because the
//! images it serves are event counts: a count must stay a count.
//!
//! Owns: building and applying the map. Never: allocates per frame (the map is built once).

use nalgebra::Point3;

use crate::camera::PinholeCamera;

/// Marks an ideal pixel whose source falls outside the image.
pub const OUTSIDE: u32 = u32::MAX;

/// The map of `camera`: entry `y * width + x` is the source index, or [`OUTSIDE`].
pub fn undistort_map(camera: &PinholeCamera) -> Vec<u32> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut map = vec![OUTSIDE; w * h];
    for y in 0..h {
        for x in 0..w {
            let ray = Point3::new(
                (x as f64 - camera.cx) / camera.fx,
                (y as f64 - camera.cy) / camera.fy,
                1.0,
            );
            if let Some(p) = camera.project(&ray) {
                let (sx, sy) = (p.x.round(), p.y.round());
                if sx >= 0.0 && sy >= 0.0 && (sx as usize) < w && (sy as usize) < h {
                    map[y * w + x] = (sy as usize * w + sx as usize) as u32;
                }
            }
        }
    }
    map
}

/// Writes `src` through `map` into `dst` (pixels from outside become `fill`).
pub fn apply_map<T: Copy>(map: &[u32], src: &[T], dst: &mut [T], fill: T) {
    for (d, &m) in dst.iter_mut().zip(map) {
        *d = if m == OUTSIDE { fill } else { src[m as usize] };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_without_distortion_and_a_moved_pixel_with_it() {
        let ideal = PinholeCamera::ideal(40, 30, 50.0, 50.0, 20.0, 15.0);
        let map = undistort_map(&ideal);
        assert!(map.iter().enumerate().all(|(i, &m)| m == i as u32));
        let mut barrel = ideal;
        barrel.distortion = [-0.3, 0.0, 0.0, 0.0, 0.0];
        let map = undistort_map(&barrel);
        // the centre stays; a corner pixel of the ideal image comes from further in
        assert_eq!(map[15 * 40 + 20], (15 * 40 + 20) as u32);
        let corner = map[40 + 1];
        assert!(corner == OUTSIDE || corner > (40 + 1) as u32);
        let src: Vec<f32> = (0..1200).map(|i| i as f32).collect();
        let mut dst = vec![0.0; 1200];
        apply_map(&undistort_map(&ideal), &src, &mut dst, -1.0);
        assert_eq!(dst, src);
    }
}
