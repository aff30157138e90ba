//! The three venue presets, shaped like the paper's scenes, and their long-term history:
//! `office` (small, furniture moved week by week), `concourse` (large hall, featureless walls,
//! heavy foot traffic), `atrium` (large, repetitive tiles, kiosks added and removed over
//! months). A venue is a pure function of (preset, seed); the furniture of any day is the
//! reference furniture with every change up to that day applied.
//!
//! Owns: geometry, textures, lamps, the box mount and the change history. Never: anything that
//! moves within a session (see `walkers.rs`).

use nalgebra::{Point3, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::lighting::{Lamp, Lighting, LightingKind};
use crate::rng::stream;
use crate::solid::{Solid, SolidKind};
use crate::texture::Texture;

/// A venue preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenePreset {
    /// Small office, objects moved.
    Office,
    /// Large hall, heavy pedestrian traffic, featureless walls.
    Concourse,
    /// Large, repetitive textures, big changes over months.
    Atrium,
}

impl ScenePreset {
    /// Name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Office => "office",
            Self::Concourse => "concourse",
            Self::Atrium => "atrium",
        }
    }

    /// Parses a command-line name.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "office" => Some(Self::Office),
            "concourse" => Some(Self::Concourse),
            "atrium" => Some(Self::Atrium),
            _ => None,
        }
    }
}

/// The chessboard poster on a wall: its inner corners are the surveyed points of the venue.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Poster {
    /// Id of the poster's solid.
    pub solid_id: u32,
    /// Squares across and down.
    pub squares: [u32; 2],
    /// Square side, m.
    pub square_m: f64,
    /// Inner corners, row by row from the top left as seen from the room (OpenCV's order for
    /// `findChessboardCorners` with pattern size (squares − 1)), world frame.
    pub corners: Vec<[f64; 3]>,
}

/// A long-term change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum ChangeAction {
    /// The object stands elsewhere from this day on.
    Moved {
        /// New centre.
        center: [f64; 3],
        /// New heading.
        yaw_rad: f64,
    },
    /// A new object appears.
    Added {
        /// The object.
        solid: Solid,
    },
    /// The object is gone.
    Removed,
}

/// One dated change of the furniture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Change {
    /// Day since the reference session.
    pub day: f64,
    /// Object concerned.
    pub object_id: u32,
    /// What happened.
    #[serde(flatten)]
    pub action: ChangeAction,
}

/// Where the box hangs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxMount {
    /// Event camera centre, m.
    pub eye: [f64; 3],
    /// A point it looks at, m.
    pub target: [f64; 3],
}

/// Most box mounts a venue has (`evsbox sim --boxes`, issue #25): its four corners.
pub const MAX_BOXES: usize = 4;

/// A venue: static shell, furniture with its history, lamps, poster and box mount.
#[derive(Debug, Clone)]
pub struct Venue {
    /// Preset.
    pub preset: ScenePreset,
    /// Floor size x, y and ceiling height, m.
    pub size: [f64; 3],
    /// Floor, walls, ceiling, pillars, poster.
    pub structure: Vec<Solid>,
    /// Furniture of the reference session.
    pub furniture: Vec<Solid>,
    /// Changes, in day order.
    pub changes: Vec<Change>,
    /// Lamp positions.
    pub lamps: Vec<[f64; 3]>,
    /// The surveyed chessboard.
    pub poster: Poster,
    /// The box.
    pub mount: BoxMount,
    /// People walking during a session.
    pub people: usize,
}

struct Builder {
    next_id: u32,
    structure: Vec<Solid>,
    furniture: Vec<Solid>,
}

impl Builder {
    fn id(&mut self) -> u32 {
        self.next_id += 1;
        self.next_id
    }

    fn structure(&mut self, center: [f64; 3], half: [f64; 3], texture: Texture) -> u32 {
        let id = self.id();
        self.structure.push(Solid {
            id,
            kind: SolidKind::Structure,
            center,
            half_extents: half,
            yaw_rad: 0.0,
            texture,
        });
        id
    }
}

fn noise(base: [f32; 3], contrast: f32, scale_m: f32, seed: u32) -> Texture {
    Texture::Noise {
        base,
        contrast,
        scale_m,
        seed,
    }
}

fn random_colour(rng: &mut impl Rng) -> [f32; 3] {
    [
        rng.random_range(0.15..0.85),
        rng.random_range(0.15..0.85),
        rng.random_range(0.15..0.85),
    ]
}

/// Furniture kinds: half extents and whether it is tall.
const DESK: [f64; 3] = [0.7, 0.35, 0.375];
const CABINET: [f64; 3] = [0.25, 0.25, 0.9];
const CRATE: [f64; 3] = [0.2, 0.2, 0.2];
const BENCH: [f64; 3] = [1.0, 0.25, 0.225];
const KIOSK: [f64; 3] = [0.75, 0.75, 1.1];
const PLANTER: [f64; 3] = [0.5, 0.5, 0.45];

/// Samples a free floor position for a footprint of radius `r`, away from `taken`.
fn free_spot(
    rng: &mut impl Rng,
    size: [f64; 3],
    r: f64,
    taken: &[([f64; 2], f64)],
) -> Option<[f64; 2]> {
    for _ in 0..200 {
        let p = [
            rng.random_range(r + 0.3..size[0] - r - 0.3),
            rng.random_range(r + 0.3..size[1] - r - 0.3),
        ];
        if taken
            .iter()
            .all(|(q, rq)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() > r + rq + 0.4)
        {
            return Some(p);
        }
    }
    None
}

fn footprint(s: &Solid) -> ([f64; 2], f64) {
    (
        [s.center[0], s.center[1]],
        (s.half_extents[0].powi(2) + s.half_extents[1].powi(2)).sqrt(),
    )
}

impl Venue {
    /// Where box `k` (0-based, below [`MAX_BOXES`]) of a venue of several hangs: box 0 is
    /// the venue's own mount in the corner (0, 0); box 1 the opposite corner, boxes 2 and 3
    /// the other two, each at the same height looking at the middle of the floor, mirrored.
    pub fn box_mount(&self, k: usize) -> BoxMount {
        let (mirror_x, mirror_y) =
            [(false, false), (true, true), (true, false), (false, true)][k % MAX_BOXES];
        let flip = |v: [f64; 3]| {
            [
                if mirror_x { self.size[0] - v[0] } else { v[0] },
                if mirror_y { self.size[1] - v[1] } else { v[1] },
                v[2],
            ]
        };
        BoxMount {
            eye: flip(self.mount.eye),
            target: flip(self.mount.target),
        }
    }

    /// The venue of `preset` for `seed`.
    pub fn new(preset: ScenePreset, seed: u64) -> Self {
        let mut rng = stream(seed, &format!("venue/{}", preset.name()));
        let (size, mount_height, people): ([f64; 3], f64, usize) = match preset {
            ScenePreset::Office => ([10.0, 7.0, 3.0], 2.7, 4),
            ScenePreset::Concourse => ([30.0, 18.0, 6.0], 4.5, 14),
            ScenePreset::Atrium => ([22.0, 22.0, 9.0], 5.0, 8),
        };
        let mut b = Builder {
            next_id: 0,
            structure: Vec::new(),
            furniture: Vec::new(),
        };
        let [sx, sy, sz] = size;
        let (wall_a, wall_b, floor) = match preset {
            ScenePreset::Office => (
                noise([0.75, 0.72, 0.65], 0.5, 0.6, 11),
                Texture::Bricks {
                    base: [0.55, 0.3, 0.22],
                    size_m: [0.25, 0.08],
                    seed: 12,
                },
                noise([0.35, 0.38, 0.45], 0.7, 0.25, 13),
            ),
            // Featureless paint: a concourse's walls give matching almost nothing.
            ScenePreset::Concourse => (
                noise([0.8, 0.8, 0.78], 0.04, 2.0, 21),
                noise([0.7, 0.72, 0.75], 0.05, 3.0, 22),
                noise([0.5, 0.5, 0.48], 0.35, 0.4, 23),
            ),
            ScenePreset::Atrium => (
                Texture::Tiles {
                    base: [0.8, 0.78, 0.7],
                    motif: [0.3, 0.35, 0.55],
                    size_m: 0.6,
                },
                Texture::Bricks {
                    base: [0.6, 0.55, 0.45],
                    size_m: [0.4, 0.2],
                    seed: 32,
                },
                Texture::Tiles {
                    base: [0.75, 0.75, 0.75],
                    motif: [0.25, 0.25, 0.25],
                    size_m: 1.0,
                },
            ),
        };
        let t = 0.1;
        b.structure(
            [sx / 2.0, sy / 2.0, -t / 2.0],
            [sx / 2.0 + t, sy / 2.0 + t, t / 2.0],
            floor,
        );
        b.structure(
            [sx / 2.0, sy / 2.0, sz + t / 2.0],
            [sx / 2.0 + t, sy / 2.0 + t, t / 2.0],
            noise([0.85, 0.85, 0.85], 0.15, 1.5, 5),
        );
        b.structure(
            [-t / 2.0, sy / 2.0, sz / 2.0],
            [t / 2.0, sy / 2.0, sz / 2.0],
            wall_a.clone(),
        );
        b.structure(
            [sx + t / 2.0, sy / 2.0, sz / 2.0],
            [t / 2.0, sy / 2.0, sz / 2.0],
            wall_a,
        );
        b.structure(
            [sx / 2.0, -t / 2.0, sz / 2.0],
            [sx / 2.0, t / 2.0, sz / 2.0],
            wall_b.clone(),
        );
        b.structure(
            [sx / 2.0, sy + t / 2.0, sz / 2.0],
            [sx / 2.0, t / 2.0, sz / 2.0],
            wall_b,
        );
        // Textured panels on the walls (signage, notice boards): the features that even a
        // featureless concourse offers.
        let panels = match preset {
            ScenePreset::Office => 6,
            ScenePreset::Concourse => 8,
            ScenePreset::Atrium => 6,
        };
        for k in 0..panels {
            let on_far_wall = k % 2 == 0;
            let w = rng.random_range(0.8..1.6);
            let h = rng.random_range(0.6..1.2);
            let z = rng
                .random_range(1.2..(sz.min(4.0) - 0.3))
                .max(h / 2.0 + 0.8);
            let texture = noise(random_colour(&mut rng), 0.9, 0.15, 100 + k);
            if on_far_wall {
                let x = rng.random_range(w..sx - w);
                b.structure([x, sy - 0.01, z], [w / 2.0, 0.01, h / 2.0], texture);
            } else {
                let y = rng.random_range(w..sy - w);
                b.structure([sx - 0.01, y, z], [0.01, w / 2.0, h / 2.0], texture);
            }
        }
        // Pillars in the large halls.
        let mut taken: Vec<([f64; 2], f64)> = Vec::new();
        if preset != ScenePreset::Office {
            for i in 1..3 {
                for j in 1..3 {
                    let c = [sx * i as f64 / 3.0, sy * j as f64 / 3.0];
                    b.structure(
                        [c[0], c[1], sz / 2.0],
                        [0.35, 0.35, sz / 2.0],
                        noise([0.6, 0.58, 0.55], 0.5, 0.3, 40 + (i * 3 + j) as u32),
                    );
                    taken.push((c, 0.5));
                }
            }
        }
        // The poster: on the wall x = 0 facing +x, its centre at phone height.
        let squares = [8u32, 6u32];
        let square_m = match preset {
            ScenePreset::Office => 0.08,
            _ => 0.12,
        };
        let (pw, ph) = (
            (squares[0] + 2) as f64 * square_m,
            (squares[1] + 2) as f64 * square_m,
        );
        let poster_center = [0.005, sy * 0.6, 1.5]; // y as in keep_clear
        let poster_id = b.structure(
            poster_center,
            [0.005, pw / 2.0, ph / 2.0],
            Texture::Chessboard {
                squares,
                square_m: square_m as f32,
            },
        );
        // Invariant: `structure()` pushed the poster on the line above.
        let poster_solid = b.structure.last().cloned().expect("just pushed");
        let mut corners = Vec::new();
        for row in 1..squares[1] {
            for col in 1..squares[0] {
                let p = poster_solid.side_point(
                    0,
                    1.0,
                    (col + 1) as f64 * square_m,
                    (row + 1) as f64 * square_m,
                );
                corners.push([p.x, p.y, p.z]);
            }
        }
        taken.extend(keep_clear(size));
        // The box in the corner (0, 0), looking at the middle of the floor.
        let mount = BoxMount {
            eye: [0.4, 0.4, mount_height],
            target: [sx * 0.55, sy * 0.55, 0.6],
        };
        // Furniture.
        let kinds: &[([f64; 3], usize)] = match preset {
            ScenePreset::Office => &[(DESK, 5), (CABINET, 3), (CRATE, 4)],
            ScenePreset::Concourse => &[(BENCH, 6), (KIOSK, 2)],
            ScenePreset::Atrium => &[(PLANTER, 8), (KIOSK, 3), (BENCH, 3)],
        };
        for &(half, count) in kinds {
            for _ in 0..count {
                let r = (half[0].powi(2) + half[1].powi(2)).sqrt();
                let Some(p) = free_spot(&mut rng, size, r, &taken) else {
                    continue;
                };
                taken.push((p, r));
                let id = b.id();
                let colour = random_colour(&mut rng);
                b.furniture.push(Solid {
                    id,
                    kind: SolidKind::Furniture,
                    center: [p[0], p[1], half[2]],
                    half_extents: half,
                    yaw_rad: rng.random_range(-0.4..0.4),
                    texture: noise(colour, 0.8, 0.2, 200 + id),
                });
            }
        }
        let lamps = lamp_grid(size);
        let mut venue = Venue {
            preset,
            size,
            structure: b.structure,
            furniture: b.furniture,
            changes: Vec::new(),
            lamps,
            poster: Poster {
                solid_id: poster_id,
                squares,
                square_m,
                corners,
            },
            mount,
            people,
        };
        venue.changes = history(&venue, seed, b.next_id);
        venue
    }

    /// The furniture on `day` (reference furniture with every change up to that day).
    pub fn furniture_on(&self, day: f64) -> Vec<Solid> {
        let mut now = self.furniture.clone();
        for change in self.changes.iter().filter(|c| c.day <= day) {
            match &change.action {
                ChangeAction::Moved { center, yaw_rad } => {
                    if let Some(s) = now.iter_mut().find(|s| s.id == change.object_id) {
                        s.center = *center;
                        s.yaw_rad = *yaw_rad;
                    }
                }
                ChangeAction::Added { solid } => now.push(solid.clone()),
                ChangeAction::Removed => now.retain(|s| s.id != change.object_id),
            }
        }
        now
    }

    /// The changes between the reference session and `day`.
    pub fn changes_until(&self, day: f64) -> Vec<Change> {
        self.changes
            .iter()
            .filter(|c| c.day <= day)
            .cloned()
            .collect()
    }

    /// The static scene on `day`: shell and furniture.
    pub fn static_scene(&self, day: f64) -> Vec<Solid> {
        let mut all = self.structure.clone();
        all.extend(self.furniture_on(day));
        all
    }

    /// Light of a session.
    pub fn lighting(&self, kind: LightingKind) -> Lighting {
        let h2 = (self.size[2] * self.size[2]) as f32;
        let lamp_power = match kind {
            LightingKind::Day => 0.25 * h2,
            LightingKind::Night => 0.05 * h2,
        };
        let sun = Vector3::new(0.3, 0.2, 1.0).normalize();
        Lighting {
            kind,
            ambient: match kind {
                LightingKind::Day => 0.35,
                LightingKind::Night => 0.015,
            },
            sun_direction: [sun.x, sun.y, sun.z],
            sun: match kind {
                LightingKind::Day => 0.5,
                LightingKind::Night => 0.0,
            },
            tint: match kind {
                LightingKind::Day => [1.0, 1.0, 1.0],
                LightingKind::Night => [1.0, 0.82, 0.6],
            },
            lamps: self
                .lamps
                .iter()
                .map(|&position| Lamp {
                    position,
                    power: lamp_power / self.lamps.len().max(1) as f32 * 4.0,
                })
                .collect(),
        }
    }

    /// True when `(x, y)` is on the floor, inside the walls, and at least `margin` from every
    /// solid that stands in the way of a walking person (floor and ceiling do not).
    pub fn is_free(&self, x: f64, y: f64, solids: &[Solid], margin: f64) -> bool {
        if x < margin || y < margin || x > self.size[0] - margin || y > self.size[1] - margin {
            return false;
        }
        solids.iter().all(|s| {
            let (bottom, top) = (
                s.center[2] - s.half_extents[2],
                s.center[2] + s.half_extents[2],
            );
            if top < 0.05 || bottom > 2.0 {
                return true;
            }
            // Distance from the point to the box's footprint rectangle.
            let (sin, cos) = s.yaw_rad.sin_cos();
            let (dx, dy) = (x - s.center[0], y - s.center[1]);
            let (lx, ly) = (cos * dx + sin * dy, -sin * dx + cos * dy);
            let ox = (lx.abs() - s.half_extents[0]).max(0.0);
            let oy = (ly.abs() - s.half_extents[1]).max(0.0);
            (ox * ox + oy * oy).sqrt() > margin
        })
    }

    /// Poster corners as points.
    pub fn poster_corners(&self) -> Vec<Point3<f64>> {
        self.poster
            .corners
            .iter()
            .map(|&c| Point3::from(c))
            .collect()
    }
}

/// Floor that furniture never takes, now or after a change: below the box, and the approach
/// to the poster (where every phone session starts).
fn keep_clear(size: [f64; 3]) -> Vec<([f64; 2], f64)> {
    let y = size[1] * 0.6;
    vec![
        ([0.4, 0.4], 1.0),
        ([0.5, y], 1.5),
        ([2.0, y], 1.5),
        ([3.3, y], 1.3),
    ]
}

fn lamp_grid(size: [f64; 3]) -> Vec<[f64; 3]> {
    let (nx, ny) = (
        (size[0] / 5.0).ceil() as usize,
        (size[1] / 5.0).ceil() as usize,
    );
    let mut lamps = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            lamps.push([
                size[0] * (i as f64 + 0.5) / nx as f64,
                size[1] * (j as f64 + 0.5) / ny as f64,
                size[2] - 0.2,
            ]);
        }
    }
    lamps
}

/// The dated long-term changes of a venue over 150 days.
fn history(venue: &Venue, seed: u64, mut next_id: u32) -> Vec<Change> {
    let mut rng = stream(seed, &format!("history/{}", venue.preset.name()));
    let mut changes = Vec::new();
    let mut taken: Vec<([f64; 2], f64)> = venue.furniture.iter().map(footprint).collect();
    taken.extend(keep_clear(venue.size));
    // Mean days between moves of one object, and monthly additions/removals.
    let (move_every, additions, removals) = match venue.preset {
        ScenePreset::Office => (14.0, 1, 1),
        ScenePreset::Concourse => (45.0, 1, 1),
        ScenePreset::Atrium => (40.0, 4, 4),
    };
    for solid in &venue.furniture {
        let mut day: f64 = 0.0;
        loop {
            day += -move_every * (1.0 - rng.random::<f64>()).ln();
            if day > 150.0 {
                break;
            }
            let r = footprint(solid).1;
            if let Some(p) = free_spot(&mut rng, venue.size, r, &taken) {
                taken.push((p, r));
                changes.push(Change {
                    day: day.max(1.0),
                    object_id: solid.id,
                    action: ChangeAction::Moved {
                        center: [p[0], p[1], solid.center[2]],
                        yaw_rad: rng.random_range(-0.6..0.6),
                    },
                });
            }
        }
    }
    for k in 0..additions {
        let half = if k % 2 == 0 { KIOSK } else { CABINET };
        let r = (half[0].powi(2) + half[1].powi(2)).sqrt();
        if let Some(p) = free_spot(&mut rng, venue.size, r, &taken) {
            taken.push((p, r));
            next_id += 1;
            changes.push(Change {
                day: rng.random_range(20.0..120.0),
                object_id: next_id,
                action: ChangeAction::Added {
                    solid: Solid {
                        id: next_id,
                        kind: SolidKind::Furniture,
                        center: [p[0], p[1], half[2]],
                        half_extents: half,
                        yaw_rad: rng.random_range(-0.5..0.5),
                        texture: noise(random_colour(&mut rng), 0.8, 0.2, 300 + next_id),
                    },
                },
            });
        }
    }
    for k in 0..removals.min(venue.furniture.len()) {
        let victim = &venue.furniture[(k * 7 + 3) % venue.furniture.len()];
        changes.push(Change {
            day: rng.random_range(25.0..120.0),
            object_id: victim.id,
            action: ChangeAction::Removed,
        });
    }
    changes.sort_by(|a, b| a.day.total_cmp(&b.day));
    changes
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue #25: the boxes of a venue hang in different corners, at one height, each
    /// looking into the floor's middle, and none outside the venue.
    #[test]
    fn each_box_hangs_in_its_own_corner_looking_at_the_floor() {
        for preset in [
            ScenePreset::Office,
            ScenePreset::Concourse,
            ScenePreset::Atrium,
        ] {
            let venue = Venue::new(preset, 1);
            let mounts: Vec<BoxMount> = (0..MAX_BOXES).map(|k| venue.box_mount(k)).collect();
            assert_eq!(mounts[0], venue.mount);
            let [sx, sy, _] = venue.size;
            for m in &mounts {
                assert!((0.0..=sx).contains(&m.eye[0]) && (0.0..=sy).contains(&m.eye[1]));
                assert_eq!(m.eye[2], venue.mount.eye[2]);
                // It looks across the middle: the target is nearer the centre than the eye.
                let from_centre = |p: [f64; 3]| (p[0] - sx / 2.0).hypot(p[1] - sy / 2.0);
                assert!(from_centre(m.target) < 0.2 * from_centre(m.eye), "{m:?}");
            }
            for (a, b) in [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)] {
                let d = (mounts[a].eye[0] - mounts[b].eye[0])
                    .hypot(mounts[a].eye[1] - mounts[b].eye[1]);
                assert!(d >= sx.min(sy) - 1.0, "boxes {a} and {b} {d:.1} m apart");
            }
        }
    }

    #[test]
    fn venues_are_deterministic_per_seed() {
        for preset in [
            ScenePreset::Office,
            ScenePreset::Concourse,
            ScenePreset::Atrium,
        ] {
            let a = Venue::new(preset, 7);
            let b = Venue::new(preset, 7);
            let c = Venue::new(preset, 8);
            assert_eq!(a.furniture, b.furniture);
            assert_eq!(a.changes, b.changes);
            assert_ne!(a.furniture, c.furniture);
        }
    }

    #[test]
    fn furniture_changes_accumulate_with_time() {
        let v = Venue::new(ScenePreset::Office, 1);
        assert_eq!(v.furniture_on(0.0), v.furniture);
        let month = v.furniture_on(30.0);
        let moved = month
            .iter()
            .filter(|s| {
                v.furniture
                    .iter()
                    .any(|r| r.id == s.id && r.center != s.center)
            })
            .count();
        assert!(moved >= 2, "{moved} objects moved in a month in the office");
        let atrium = Venue::new(ScenePreset::Atrium, 1);
        let later = atrium.furniture_on(150.0);
        assert!(later
            .iter()
            .any(|s| !atrium.furniture.iter().any(|r| r.id == s.id)));
        assert!(atrium
            .furniture
            .iter()
            .any(|r| !later.iter().any(|s| s.id == r.id)));
    }

    #[test]
    fn poster_corners_lie_on_the_wall_in_reading_order() {
        let v = Venue::new(ScenePreset::Office, 3);
        let c = v.poster_corners();
        assert_eq!(c.len(), 7 * 5);
        // Seen from the room (looking along −x), the first row runs to the right (+y) and rows
        // go down.
        assert!(c.iter().all(|p| (p.x - 0.01).abs() < 1e-9));
        assert!(c[1].y > c[0].y && (c[1].z - c[0].z).abs() < 1e-12);
        assert!(c[7].z < c[0].z);
        assert!(((c[0] - c[1]).norm() - 0.08).abs() < 1e-9);
    }
}
