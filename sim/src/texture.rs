//! Procedural surface textures, addressed in metres on the surface so that detail has a fixed
//! physical size whatever the distance: rich noise for feature matching, bricks and tiles for
//! repetition, near-plain paint for the featureless walls of a concourse, a chessboard
//! poster whose corners are known exactly (the reprojection test and calibration use it), and
//! the stripes and lettering of clothes.
//!
//! Owns: albedo as a function of surface coordinates. Never: lighting or randomness at render
//! time (every texture is a pure function of its parameters).

use serde::{Deserialize, Serialize};

/// Linear RGB reflectance in [0, 1].
pub type Albedo = [f32; 3];

/// A texture; `seed` decorrelates two textures of the same kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Texture {
    /// Multi-octave value noise around `base` (blotches from `scale_m` down to 1/8 of it).
    Noise {
        /// Mean colour.
        base: Albedo,
        /// Relative amplitude (0 = plain).
        contrast: f32,
        /// Size of the largest blotches, m.
        scale_m: f32,
        /// Decorrelation.
        seed: u32,
    },
    /// Bricks of `size_m` with mortar lines and per-brick tone.
    Bricks {
        /// Brick colour.
        base: Albedo,
        /// Brick width and height, m.
        size_m: [f32; 2],
        /// Decorrelation.
        seed: u32,
    },
    /// Identical square tiles with an inner motif: a repetitive texture (atrium floors).
    Tiles {
        /// Tile colour.
        base: Albedo,
        /// Motif colour.
        motif: Albedo,
        /// Tile side, m.
        size_m: f32,
    },
    /// A chessboard of `squares` (columns × rows) of side `square_m`, with its top-left
    /// square dark, on a white margin of one square; `u`, `v` from the poster's top-left.
    Chessboard {
        /// Squares across and down.
        squares: [u32; 2],
        /// Square side, m.
        square_m: f32,
    },
    /// Stripes of two colours, each `width_m` wide, across `u` (vertical stripes) or `v`
    /// (horizontal ones): a striped shirt.
    Stripes {
        /// First colour.
        a: Albedo,
        /// Second colour.
        b: Albedo,
        /// Width of one stripe, m.
        width_m: f32,
        /// Stripes run up and down (they change along `u`).
        vertical: bool,
    },
    /// A band of block letters (5 × 7 cells each, `glyph_m` wide, their shapes drawn from
    /// `seed`) across a plain `base`, its top `band_top_m` below the surface's top edge: the
    /// print on a shirt's chest.
    Lettering {
        /// Cloth colour.
        base: Albedo,
        /// Ink colour.
        ink: Albedo,
        /// Width of one letter, m (its height is 1.4 times that).
        glyph_m: f32,
        /// Distance of the band's top below the top edge, m.
        band_top_m: f32,
        /// Decorrelation.
        seed: u32,
    },
}

/// Deterministic integer hash (a 32-bit avalanche mix) of a lattice cell.
fn hash3(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

fn unit(h: u32) -> f32 {
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Value noise in [0, 1] with smooth (C1) interpolation between lattice values.
fn value_noise(u: f32, v: f32, seed: u32) -> f32 {
    let (iu, iv) = (u.floor(), v.floor());
    let (fu, fv) = (u - iu, v - iv);
    let (iu, iv) = (iu as i32, iv as i32);
    let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
    let (su, sv) = (smooth(fu), smooth(fv));
    let a = unit(hash3(iu, iv, seed));
    let b = unit(hash3(iu + 1, iv, seed));
    let c = unit(hash3(iu, iv + 1, seed));
    let d = unit(hash3(iu + 1, iv + 1, seed));
    let top = a + (b - a) * su;
    let bottom = c + (d - c) * su;
    top + (bottom - top) * sv
}

fn scale(c: Albedo, k: f32) -> Albedo {
    [
        (c[0] * k).clamp(0.0, 1.0),
        (c[1] * k).clamp(0.0, 1.0),
        (c[2] * k).clamp(0.0, 1.0),
    ]
}

impl Texture {
    /// One colour, no pattern (a noise of contrast 0): for the truth of a person's box and
    /// for test solids, whose look does not matter.
    pub fn plain(base: Albedo) -> Self {
        Texture::Noise {
            base,
            contrast: 0.0,
            scale_m: 1.0,
            seed: 0,
        }
    }

    /// Albedo at surface coordinates (`u`, `v`) in metres.
    pub fn albedo(&self, u: f32, v: f32) -> Albedo {
        match *self {
            Texture::Noise {
                base,
                contrast,
                scale_m,
                seed,
            } => {
                let (mut sum, mut weight, mut freq, mut amp) = (0.0, 0.0, 1.0 / scale_m, 1.0);
                for octave in 0..4u32 {
                    sum += amp * value_noise(u * freq, v * freq, seed.wrapping_add(octave * 7919));
                    weight += amp;
                    freq *= 2.0;
                    amp *= 0.6;
                }
                let n = sum / weight; // in [0, 1], mean ≈ 0.5
                                      // Sharpen the noise into blobs so corners and blob detectors find structure.
                let blob = ((n - 0.5) * 4.0).clamp(-1.0, 1.0);
                scale(base, 1.0 + contrast * blob)
            }
            Texture::Bricks { base, size_m, seed } => {
                let row = (v / size_m[1]).floor();
                let offset = if (row as i64).rem_euclid(2) == 1 {
                    0.5
                } else {
                    0.0
                };
                let col = (u / size_m[0] + offset).floor();
                let fu = u / size_m[0] + offset - col;
                let fv = v / size_m[1] - row;
                let mortar = 0.06;
                if fu < mortar || fv < mortar * size_m[0] / size_m[1] {
                    return [0.75, 0.74, 0.70];
                }
                let tone = 0.7 + 0.6 * unit(hash3(col as i32, row as i32, seed));
                scale(base, tone)
            }
            Texture::Tiles {
                base,
                motif,
                size_m,
            } => {
                let fu = (u / size_m).rem_euclid(1.0);
                let fv = (v / size_m).rem_euclid(1.0);
                let grout = 0.04;
                if fu < grout || fv < grout {
                    return [0.2, 0.2, 0.2];
                }
                // A diamond and a dot, the same in every tile.
                let (du, dv) = (fu - 0.5, fv - 0.5);
                if du.abs() + dv.abs() < 0.28 && du.abs() + dv.abs() > 0.18 {
                    return motif;
                }
                if (du - 0.25).powi(2) + (dv + 0.25).powi(2) < 0.004 {
                    return motif;
                }
                base
            }
            Texture::Chessboard { squares, square_m } => {
                let (cu, cv) = (u / square_m - 1.0, v / square_m - 1.0);
                if cu < 0.0 || cv < 0.0 || cu >= squares[0] as f32 || cv >= squares[1] as f32 {
                    return [0.9, 0.9, 0.9];
                }
                if (cu.floor() as i64 + cv.floor() as i64).rem_euclid(2) == 0 {
                    [0.05, 0.05, 0.05]
                } else {
                    [0.9, 0.9, 0.9]
                }
            }
            Texture::Stripes {
                a,
                b,
                width_m,
                vertical,
            } => {
                let along = if vertical { u } else { v };
                if (along / width_m).floor() as i64 % 2 == 0 {
                    a
                } else {
                    b
                }
            }
            Texture::Lettering {
                base,
                ink,
                glyph_m,
                band_top_m,
                seed,
            } => {
                let glyph_h = 1.4 * glyph_m;
                let dv = v - band_top_m;
                if dv < 0.0 || dv >= glyph_h {
                    return base;
                }
                // A letter and a one-cell gap are 6 cells wide; each letter a 5 × 7 grid.
                let cell = glyph_m / 5.0;
                let (col, row) = ((u / cell).floor() as i32, (dv / (glyph_h / 7.0)) as i32);
                let (letter, x) = (col.div_euclid(6), col.rem_euclid(6));
                if x == 5 || unit(hash3(letter * 8 + x, row, seed)) > 0.45 {
                    base
                } else {
                    ink
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_and_varies() {
        let t = Texture::Noise {
            base: [0.5, 0.4, 0.3],
            contrast: 0.8,
            scale_m: 0.3,
            seed: 3,
        };
        assert_eq!(t.albedo(1.234, 0.5), t.albedo(1.234, 0.5));
        let samples: Vec<f32> = (0..200)
            .map(|i| t.albedo(i as f32 * 0.037, 0.2)[0])
            .collect();
        let (lo, hi) = samples
            .iter()
            .fold((1.0f32, 0.0f32), |(lo, hi), &s| (lo.min(s), hi.max(s)));
        assert!(hi - lo > 0.4, "noise spans {lo}..{hi}");
    }

    #[test]
    fn chessboard_squares_alternate_from_a_dark_top_left() {
        let t = Texture::Chessboard {
            squares: [4, 3],
            square_m: 0.1,
        };
        assert_eq!(t.albedo(0.05, 0.05), [0.9; 3]); // margin
        assert_eq!(t.albedo(0.15, 0.15), [0.05; 3]); // first square
        assert_eq!(t.albedo(0.25, 0.15), [0.9; 3]);
        assert_eq!(t.albedo(0.25, 0.25), [0.05; 3]);
    }

    #[test]
    fn stripes_alternate_along_their_axis_only() {
        let t = Texture::Stripes {
            a: [0.9; 3],
            b: [0.1; 3],
            width_m: 0.05,
            vertical: false,
        };
        assert_eq!(t.albedo(0.3, 0.025), [0.9; 3]);
        assert_eq!(t.albedo(0.3, 0.075), [0.1; 3]);
        assert_eq!(t.albedo(0.7, 0.075), [0.1; 3]);
        let t = Texture::Stripes {
            a: [0.9; 3],
            b: [0.1; 3],
            width_m: 0.05,
            vertical: true,
        };
        assert_eq!(t.albedo(0.075, 0.3), [0.1; 3]);
    }

    #[test]
    fn lettering_inks_only_its_band_and_varies_by_letter() {
        let t = Texture::Lettering {
            base: [0.8; 3],
            ink: [0.1; 3],
            glyph_m: 0.05,
            band_top_m: 0.1,
            seed: 4,
        };
        let ink = |v0: f32, v1: f32| {
            (0..400)
                .filter(|&i| {
                    let (u, v) = (i as f32 * 0.0011, v0 + (v1 - v0) * (i % 19) as f32 / 19.0);
                    t.albedo(u, v) == [0.1; 3]
                })
                .count()
        };
        assert_eq!(ink(0.0, 0.099), 0, "above the band");
        assert_eq!(ink(0.171, 0.3), 0, "below the band");
        let inside = ink(0.1, 0.17);
        assert!((80..300).contains(&inside), "{inside} of 400 inked");
        let letter = |k: i32| -> Vec<bool> {
            (0..35)
                .map(|c| {
                    t.albedo(
                        (k * 6 + c % 5) as f32 * 0.01 + 0.005,
                        0.105 + (c / 5) as f32 * 0.01,
                    ) == [0.1; 3]
                })
                .collect()
        };
        assert_ne!(letter(0), letter(1));
    }

    #[test]
    fn tiles_repeat_exactly() {
        let t = Texture::Tiles {
            base: [0.8, 0.8, 0.7],
            motif: [0.2, 0.3, 0.6],
            size_m: 0.5,
        };
        for i in 0..50 {
            // Binary fractions, so the shifted coordinates are exact.
            let (u, v) = (i as f32 / 64.0, (i * 3 % 64) as f32 / 64.0);
            assert_eq!(t.albedo(u, v), t.albedo(u + 1.0, v + 1.5));
        }
    }
}
