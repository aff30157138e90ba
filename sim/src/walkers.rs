//! Everything that moves within a session: people walking closed loops through the free floor
//! (the short-term changes the box must track) and the phone user, whose handheld camera looks
//! roughly where they walk, swaying as a hand does.
//!
//! A person is drawn as six boxes that share their id: head, torso, two arms and two legs,
//! the limbs swinging with the gait (forward and back along the walk: the world's boxes stay
//! upright), in clothes with real-scale patterns (prints, stripes, lettering). Their ground
//! truth is the one box around the whole body, [`Walker::solid_at`].
//!
//! Owns: paths, poses and limbs as functions of session time. Never: rendering.

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rand::Rng;

use crate::rig::camera_looking;
use crate::rng::stream;
use crate::solid::{Solid, SolidKind};
use crate::texture::Texture;
use crate::venue::Venue;

/// Ids of people start here (furniture and structure stay below).
pub const FIRST_PERSON_ID: u32 = 1000;

/// Someone walking a closed loop at constant speed.
#[derive(Debug, Clone)]
pub struct Walker {
    /// Solid id.
    pub id: u32,
    waypoints: Vec<[f64; 2]>,
    /// Arc length at each waypoint; the last entry closes the loop.
    cumulative: Vec<f64>,
    speed_mps: f64,
    start_m: f64,
    half_extents: [f64; 3],
    look: Look,
    /// How far behind the path the body walks, m: a phone's holder is behind the phone.
    behind_m: f64,
}

/// What a person wears and how they swing their limbs.
#[derive(Debug, Clone)]
struct Look {
    shirt: Texture,
    trousers: Texture,
    skin: Texture,
    /// Distance walked in one gait cycle (two steps), m.
    cycle_m: f64,
    /// Gait phase at the start of the loop, rad.
    phase: f64,
    /// The arms are held forward (a phone's holder), not swinging.
    arms_forward: bool,
}

impl Look {
    /// No pattern at all: for walks that are never drawn (the phone's own path).
    fn plain() -> Self {
        Self {
            shirt: Texture::plain([0.0; 3]),
            trousers: Texture::plain([0.0; 3]),
            skin: Texture::plain([0.0; 3]),
            cycle_m: 1.4,
            phase: 0.0,
            arms_forward: false,
        }
    }
}

/// How far a leg box swings forward and back from its hip, m (its foot, in a real gait,
/// swings about ±0.35 m; an upright box stands for the whole leg).
const LEG_SWING_M: f64 = 0.07;
/// How far an arm box swings, m.
const ARM_SWING_M: f64 = 0.09;

fn segment_is_free(venue: &Venue, a: [f64; 2], b: [f64; 2], solids: &[Solid], margin: f64) -> bool {
    let length = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let steps = (length / 0.25).ceil().max(1.0) as usize;
    (0..=steps).all(|k| {
        let f = k as f64 / steps as f64;
        venue.is_free(
            a[0] + f * (b[0] - a[0]),
            a[1] + f * (b[1] - a[1]),
            solids,
            margin,
        )
    })
}

/// A way around what stands between `from` and `to` over the free floor (`margin` clear of
/// everything), as waypoints after `from` ending at `to`, each leg straight and free; None
/// when no way exists. A* on a 0.25 m grid, its path pulled taut by line of sight.
fn route(
    venue: &Venue,
    solids: &[Solid],
    from: [f64; 2],
    to: [f64; 2],
    margin: f64,
) -> Option<Vec<[f64; 2]>> {
    const CELL_M: f64 = 0.25;
    let cells = |v: f64| (v / CELL_M).floor() as i32;
    let (nx, ny) = (cells(venue.size[0]), cells(venue.size[1]));
    let centre = |(i, j): (i32, i32)| [(i as f64 + 0.5) * CELL_M, (j as f64 + 0.5) * CELL_M];
    let free = |c: (i32, i32)| {
        c.0 >= 0 && c.1 >= 0 && c.0 < nx && c.1 < ny && {
            let p = centre(c);
            venue.is_free(p[0], p[1], solids, margin)
        }
    };
    let (start, goal) = (
        (cells(from[0]), cells(from[1])),
        (cells(to[0]), cells(to[1])),
    );
    let millimetres = |a: (i32, i32), b: (i32, i32)| {
        ((((a.0 - b.0).pow(2) + (a.1 - b.1).pow(2)) as f64).sqrt() * CELL_M * 1000.0) as u64
    };
    let (cells_on_the_way, _) = pathfinding::prelude::astar(
        &start,
        |&c| {
            let mut next = Vec::with_capacity(8);
            for (di, dj) in [
                (-1, -1),
                (-1, 0),
                (-1, 1),
                (0, -1),
                (0, 1),
                (1, -1),
                (1, 0),
                (1, 1),
            ] {
                let n = (c.0 + di, c.1 + dj);
                // The start's cell may touch an obstacle (its margin is smaller).
                if n == goal || free(n) {
                    next.push((n, millimetres(c, n)));
                }
            }
            next
        },
        |&c| millimetres(c, goal),
        |&c| c == goal,
    )?;
    let mut points: Vec<[f64; 2]> = cells_on_the_way.into_iter().map(centre).collect();
    if let Some(first) = points.first_mut() {
        *first = from;
    }
    if let Some(last) = points.last_mut() {
        *last = to;
    }
    // Taut: from each corner, straight to the furthest point still in sight.
    let mut taut = Vec::new();
    let mut at = 0;
    while at + 1 < points.len() {
        let next = (at + 1..points.len())
            .rev()
            .find(|&k| segment_is_free(venue, points[at], points[k], solids, margin))
            .unwrap_or(at + 1);
        taut.push(points[next]);
        at = next;
    }
    Some(taut)
}

fn loop_path(
    venue: &Venue,
    solids: &[Solid],
    rng: &mut impl Rng,
    points: usize,
    margin: f64,
) -> Vec<[f64; 2]> {
    let [sx, sy, _] = venue.size;
    let mut path: Vec<[f64; 2]> = Vec::new();
    let mut tries = 0;
    while path.len() < points && tries < 2000 {
        tries += 1;
        let p = [
            rng.random_range(margin..sx - margin),
            rng.random_range(margin..sy - margin),
        ];
        if !venue.is_free(p[0], p[1], solids, margin) {
            continue;
        }
        if let Some(&last) = path.last() {
            if !segment_is_free(venue, last, p, solids, margin) {
                continue;
            }
        }
        let closing = path.len() + 1 == points;
        if closing && !segment_is_free(venue, p, path[0], solids, margin) {
            continue;
        }
        path.push(p);
    }
    if path.len() >= 2 && !segment_is_free(venue, path[path.len() - 1], path[0], solids, margin) {
        path.truncate(2); // an out-and-back walk along a free segment
    }
    if path.len() < 2 {
        // A venue too cluttered for a loop: walk back and forth in the middle.
        path = vec![[sx * 0.4, sy * 0.5], [sx * 0.6, sy * 0.5]];
    }
    path
}

impl Walker {
    fn new(
        id: u32,
        waypoints: Vec<[f64; 2]>,
        speed_mps: f64,
        start_m: f64,
        half_extents: [f64; 3],
        look: Look,
    ) -> Self {
        let mut cumulative = vec![0.0];
        for k in 0..waypoints.len() {
            let (a, b) = (waypoints[k], waypoints[(k + 1) % waypoints.len()]);
            let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            cumulative.push(cumulative[k] + d);
        }
        Self {
            id,
            waypoints,
            cumulative,
            speed_mps,
            start_m,
            half_extents,
            look,
            behind_m: 0.0,
        }
    }

    /// Floor position and heading (rad) at session time `t_s`.
    pub fn position(&self, t_s: f64) -> ([f64; 2], f64) {
        let total = *self.cumulative.last().unwrap_or(&0.0);
        if total <= 0.0 {
            return (self.waypoints[0], 0.0);
        }
        let s = (self.start_m + self.speed_mps * t_s).rem_euclid(total);
        let k = self
            .cumulative
            .windows(2)
            .position(|w| s >= w[0] && s < w[1])
            .unwrap_or(0);
        let (a, b) = (
            self.waypoints[k],
            self.waypoints[(k + 1) % self.waypoints.len()],
        );
        let length = self.cumulative[k + 1] - self.cumulative[k];
        let f = if length > 0.0 {
            (s - self.cumulative[k]) / length
        } else {
            0.0
        };
        (
            [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])],
            (b[1] - a[1]).atan2(b[0] - a[0]),
        )
    }

    /// Where the body stands at `t_s` (behind the path by `behind_m`), and its heading.
    fn body_position(&self, t_s: f64) -> ([f64; 2], f64) {
        let (p, heading) = self.position(t_s);
        (
            [
                p[0] - self.behind_m * heading.cos(),
                p[1] - self.behind_m * heading.sin(),
            ],
            heading,
        )
    }

    /// The box around the whole person at `t_s` (facing the walking direction): the ground
    /// truth of where they are. Every part of [`Walker::parts_at`] lies inside it.
    pub fn solid_at(&self, t_s: f64) -> Solid {
        let (p, heading) = self.body_position(t_s);
        Solid {
            id: self.id,
            kind: SolidKind::Person,
            center: [p[0], p[1], self.half_extents[2]],
            half_extents: self.half_extents,
            yaw_rad: heading + std::f64::consts::FRAC_PI_2,
            texture: self.look.shirt.clone(),
        }
    }

    /// The person as drawn at `t_s`: head, torso, two arms and two legs, each a box with the
    /// person's id. The limbs swing along the walk with the gait's phase, arms against legs;
    /// proportions are a standing adult's (legs 0.47 of the height, head 0.15).
    pub fn parts_at(&self, t_s: f64) -> [Solid; 6] {
        let (p, heading) = self.body_position(t_s);
        let height = 2.0 * self.half_extents[2];
        let walked = self.start_m + self.speed_mps * t_s;
        let swing = (std::f64::consts::TAU * walked / self.look.cycle_m + self.look.phase).sin();
        let (across, forward) = (
            [-heading.sin(), heading.cos()],
            [heading.cos(), heading.sin()],
        );
        let yaw_rad = heading + std::f64::consts::FRAC_PI_2;
        let part =
            |side_m: f64, ahead_m: f64, z: [f64; 2], half: [f64; 2], texture: &Texture| Solid {
                id: self.id,
                kind: SolidKind::Person,
                center: [
                    p[0] + side_m * across[0] + ahead_m * forward[0],
                    p[1] + side_m * across[1] + ahead_m * forward[1],
                    height * (z[0] + z[1]) / 2.0,
                ],
                half_extents: [half[0], half[1], height * (z[1] - z[0]) / 2.0],
                yaw_rad,
                texture: texture.clone(),
            };
        let look = &self.look;
        let (left_arm, right_arm) = if look.arms_forward {
            (ARM_SWING_M, ARM_SWING_M)
        } else {
            (-ARM_SWING_M * swing, ARM_SWING_M * swing)
        };
        [
            part(0.0, 0.0, [0.85, 1.0], [0.085, 0.10], &look.skin),
            part(0.0, 0.0, [0.47, 0.85], [0.16, 0.12], &look.shirt),
            part(0.205, left_arm, [0.50, 0.84], [0.045, 0.05], &look.shirt),
            part(-0.205, right_arm, [0.50, 0.84], [0.045, 0.05], &look.shirt),
            part(
                0.10,
                LEG_SWING_M * swing,
                [0.0, 0.47],
                [0.075, 0.08],
                &look.trousers,
            ),
            part(
                -0.10,
                -LEG_SWING_M * swing,
                [0.0, 0.47],
                [0.075, 0.08],
                &look.trousers,
            ),
        ]
    }

    /// Speed, m/s.
    pub fn speed_mps(&self) -> f64 {
        self.speed_mps
    }
}

/// A person's clothes and gait. The shirt's colour is drawn from `rng` (the walk's stream,
/// whose draw order is the datasets'); the rest from `look_rng`, a stream of its own, so that
/// paths and speeds stay what they were before people had limbs.
fn clothes(rng: &mut impl Rng, look_rng: &mut impl Rng, seed: u32) -> Look {
    let base = [
        rng.random_range(0.1..0.9),
        rng.random_range(0.1..0.9),
        rng.random_range(0.1..0.9),
    ];
    // A second colour that stands out from the first (a stripe, the ink of a print).
    let other = base.map(|c| if c > 0.5 { c * 0.25 } else { 0.6 + c * 0.4 });
    let shirt = match look_rng.random_range(0..4) {
        0 => Texture::Noise {
            base,
            contrast: 0.7,
            scale_m: 0.15,
            seed,
        },
        1 => Texture::Stripes {
            a: base,
            b: other,
            width_m: look_rng.random_range(0.015..0.06),
            vertical: false,
        },
        2 => Texture::Stripes {
            a: base,
            b: other,
            width_m: look_rng.random_range(0.015..0.05),
            vertical: true,
        },
        _ => Texture::Lettering {
            base,
            ink: other,
            glyph_m: look_rng.random_range(0.03..0.07),
            band_top_m: look_rng.random_range(0.08..0.2),
            seed,
        },
    };
    const TROUSERS: [[f32; 3]; 4] = [
        [0.08, 0.12, 0.28], // denim
        [0.05, 0.05, 0.06], // black
        [0.45, 0.40, 0.28], // khaki
        [0.30, 0.30, 0.32], // grey
    ];
    const SKIN: [[f32; 3]; 4] = [
        [0.80, 0.60, 0.50],
        [0.65, 0.45, 0.33],
        [0.45, 0.30, 0.20],
        [0.30, 0.19, 0.12],
    ];
    Look {
        shirt,
        trousers: Texture::Noise {
            base: TROUSERS[look_rng.random_range(0..TROUSERS.len())],
            contrast: 0.3,
            scale_m: 0.08,
            seed: seed + 1,
        },
        skin: Texture::Noise {
            base: SKIN[look_rng.random_range(0..SKIN.len())],
            contrast: 0.15,
            scale_m: 0.05,
            seed: seed + 2,
        },
        cycle_m: look_rng.random_range(1.2..1.6),
        phase: look_rng.random_range(0.0..std::f64::consts::TAU),
        arms_forward: false,
    }
}

/// The people of session `session` (their number is the venue's).
pub fn people(venue: &Venue, static_scene: &[Solid], seed: u64, session: &str) -> Vec<Walker> {
    let mut rng = stream(seed, &format!("people/{session}"));
    (0..venue.people)
        .map(|k| {
            let path = loop_path(venue, static_scene, &mut rng, 5, 0.6);
            let height = rng.random_range(1.55..1.9);
            let mut look_rng = stream(seed, &format!("look/{session}/{k}"));
            let look = clothes(&mut rng, &mut look_rng, 5000 + k as u32);
            Walker::new(
                FIRST_PERSON_ID + k as u32,
                path,
                rng.random_range(0.9..1.5),
                rng.random_range(0.0..50.0),
                [0.25, 0.16, height / 2.0],
                look,
            )
        })
        .collect()
}

/// The phone user of a session: a walk plus hand sway. Every session starts in front of the
/// venue's chessboard poster, looking at it for the first [`PhoneTrace::ONBOARDING_S`] seconds
/// (an AR app's "scan the marker" start), so each session has queries whose ground truth can
/// be checked against surveyed points.
#[derive(Debug, Clone)]
pub struct PhoneTrace {
    walk: Walker,
    height_m: f64,
    yaw_bias: f64,
    poster_centre: Point3<f64>,
}

impl PhoneTrace {
    /// Seconds at the start during which the phone looks at the poster.
    pub const ONBOARDING_S: f64 = 1.0;

    /// The phone trace of session `session`.
    pub fn new(venue: &Venue, static_scene: &[Solid], seed: u64, session: &str) -> Self {
        let mut rng = stream(seed, &format!("phone/{session}"));
        let corners = venue.poster_corners();
        let poster_centre = Point3::from(
            corners
                .iter()
                .fold(Vector3::zeros(), |acc, p| acc + p.coords)
                / corners.len() as f64,
        );
        let start = [
            poster_centre.x + rng.random_range(1.6..2.2),
            poster_centre.y + rng.random_range(-0.4..0.4),
        ];
        let mut path = vec![start];
        let tour = loop_path(venue, static_scene, &mut rng, 5, 1.0);
        if segment_is_free(venue, start, tour[0], static_scene, 0.5) {
            path.extend(tour);
        } else {
            // Something stands between the poster and the tour: walk around it, as a person
            // does (before, the phone walked 0.8 m back and forth in front of the poster for
            // the whole session, and no holder's walk could be told from another's).
            match route(venue, static_scene, start, tour[0], 0.5) {
                Some(way) => {
                    path.extend(way);
                    path.extend_from_slice(&tour[1..]);
                }
                None => path.push([start[0] + 0.8, start[1]]),
            }
        }
        let walk = Walker::new(
            0,
            path,
            rng.random_range(0.8..1.1),
            0.0,
            [0.0; 3],
            Look::plain(),
        );
        Self {
            walk,
            height_m: rng.random_range(1.35..1.6),
            yaw_bias: rng.random_range(-0.3..0.3),
            poster_centre,
        }
    }

    /// The person holding the phone, as the box sees them: walking the phone's path with the
    /// phone held [`PhoneTrace::HOLD_AHEAD_M`] in front of their body's middle (so the phone's
    /// own camera, looking ahead, never sees them), with solid id `id`.
    pub fn holder(&self, id: u32, seed: u64, session: &str) -> Walker {
        let mut rng = stream(seed, &format!("holder/{session}"));
        let height = (self.height_m + rng.random_range(0.2..0.3)).min(1.95);
        let mut look_rng = stream(seed, &format!("look/holder/{session}"));
        let mut look = clothes(&mut rng, &mut look_rng, 7000 + id);
        look.arms_forward = true; // holding the phone in front
        let mut holder = self.walk.clone();
        holder.id = id;
        holder.half_extents = [0.25, 0.16, height / 2.0];
        holder.look = look;
        holder.behind_m = Self::HOLD_AHEAD_M;
        holder
    }

    /// How far in front of the holder's body the phone is held, m.
    pub const HOLD_AHEAD_M: f64 = 0.35;

    /// Pose of the phone camera at session time `t_s` (OpenCV camera axes).
    pub fn world_from_camera(&self, t_s: f64) -> Isometry3<f64> {
        let (p, heading) = self.walk.position(t_s);
        let tau = std::f64::consts::TAU;
        let yaw = heading + self.yaw_bias + 0.35 * (tau * t_s / 7.0).sin();
        let pitch = -0.12 + 0.06 * (tau * t_s / 5.0).sin();
        let roll = 0.04 * (tau * t_s / 3.0).sin();
        let eye = Point3::new(p[0], p[1], self.height_m + 0.02 * (tau * t_s / 0.9).sin());
        let forward = if t_s < Self::ONBOARDING_S {
            self.poster_centre - eye
        } else {
            Vector3::new(
                yaw.cos() * pitch.cos(),
                yaw.sin() * pitch.cos(),
                pitch.sin(),
            )
        };
        let pose = camera_looking(&eye, &forward);
        let twist = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        Isometry3::from_parts(pose.translation, pose.rotation * twist)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::venue::ScenePreset;

    #[test]
    fn a_persons_parts_stay_in_their_box_and_the_limbs_swing_against_each_other() {
        let venue = Venue::new(ScenePreset::Concourse, 4);
        let scene = venue.static_scene(0.0);
        let walkers = people(&venue, &scene, 4, "week1");
        let mut shirts = std::collections::HashSet::new();
        for w in &walkers {
            shirts.insert(std::mem::discriminant(&w.look.shirt));
            let (mut leg_apart, mut arm_apart): (f64, f64) = (0.0, 0.0);
            for k in 0..40 {
                let t = k as f64 * 0.05;
                let body = w.solid_at(t);
                let parts = w.parts_at(t);
                let (s, c) = body.yaw_rad.sin_cos();
                for part in &parts {
                    assert_eq!(part.id, w.id);
                    for corner in part.corners() {
                        // Into the body's frame: every corner inside its box (1 mm slack).
                        let (dx, dy) = (corner.x - body.center[0], corner.y - body.center[1]);
                        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
                        let lz = corner.z - body.center[2];
                        for (l, h) in [lx, ly, lz].iter().zip(body.half_extents) {
                            assert!(l.abs() <= h + 1e-3, "{l} beyond {h}");
                        }
                    }
                }
                // Along the walk, a leg ahead means the other behind, and the arm on its
                // side behind.
                let (_, heading) = w.position(t);
                let ahead = |p: &Solid| {
                    (p.center[0] - body.center[0]) * heading.cos()
                        + (p.center[1] - body.center[1]) * heading.sin()
                };
                let (left_leg, right_leg, left_arm) =
                    (ahead(&parts[4]), ahead(&parts[5]), ahead(&parts[2]));
                assert!((left_leg + right_leg).abs() < 1e-9);
                assert!(left_leg * left_arm <= 1e-12);
                leg_apart = leg_apart.max((left_leg - right_leg).abs());
                arm_apart = arm_apart.max(left_arm.abs());
            }
            // Two seconds of walking cover more than one gait cycle.
            assert!(leg_apart > 1.5 * LEG_SWING_M, "{leg_apart}");
            assert!(arm_apart > 0.75 * ARM_SWING_M, "{arm_apart}");
        }
        assert!(shirts.len() >= 2, "everyone dressed alike");
    }

    #[test]
    fn people_walk_at_their_speed_through_free_floor() {
        let venue = Venue::new(ScenePreset::Office, 2);
        let scene = venue.static_scene(0.0);
        let walkers = people(&venue, &scene, 2, "week1");
        assert_eq!(walkers.len(), venue.people);
        for w in &walkers {
            let (a, _) = w.position(1.0);
            let (b, _) = w.position(1.1);
            let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            // Constant speed, except where a short step turns a corner.
            assert!(d <= w.speed_mps() * 0.1 + 1e-9, "{d}");
            assert!(venue.is_free(a[0], a[1], &scene, 0.3));
        }
    }

    /// Where something stands between the poster and the phone's tour, the phone walks
    /// around it instead of staying in front of the poster: in every scene and seed it gets
    /// metres away within the session, through free floor.
    #[test]
    fn the_phone_walks_away_from_the_poster_through_free_floor() {
        let mut routed = 0;
        for preset in [
            ScenePreset::Office,
            ScenePreset::Concourse,
            ScenePreset::Atrium,
        ] {
            for seed in 1..=12 {
                let venue = Venue::new(preset, seed);
                let scene = venue.static_scene(0.0);
                let phone = PhoneTrace::new(&venue, &scene, seed, "week1");
                let start = phone.walk.waypoints[0];
                if !segment_is_free(&venue, start, phone.walk.waypoints[1], &scene, 0.5) {
                    panic!("{preset:?} seed {seed}: the first leg is blocked");
                }
                routed += usize::from(phone.walk.waypoints.len() > 6);
                let mut furthest: f64 = 0.0;
                for k in 0..=80 {
                    let (p, _) = phone.walk.position(k as f64 * 0.1);
                    furthest = furthest.max((p[0] - start[0]).hypot(p[1] - start[1]));
                    assert!(
                        venue.is_free(p[0], p[1], &scene, 0.3),
                        "{preset:?} seed {seed}: {p:?} at {k}"
                    );
                }
                // (The old way, blocked: 0.8 m back and forth; a small office's tour stays
                // within about 2 m.)
                assert!(furthest > 1.2, "{preset:?} seed {seed}: {furthest:.2} m");
            }
        }
        // The detour is taken somewhere (else this test says nothing about it).
        assert!(routed > 0);
    }

    #[test]
    fn route_goes_around_a_wall_and_each_leg_is_free() {
        let venue = Venue::new(ScenePreset::Concourse, 1);
        let scene = venue.static_scene(0.0);
        let from = [3.0, 9.0];
        let to = (0..20)
            .map(|k| [27.0, 9.0 + 0.25 * k as f64])
            .find(|p| venue.is_free(p[0], p[1], &scene, 0.5))
            .expect("free floor at the other end");
        let mut wall = scene.clone();
        wall.push(Solid {
            id: 99_999,
            kind: SolidKind::Furniture,
            center: [15.0, 8.0, 1.0],
            half_extents: [0.2, 6.0, 1.0],
            yaw_rad: 0.0,
            texture: Texture::plain([0.5; 3]),
        });
        assert!(!segment_is_free(&venue, from, to, &wall, 0.5));
        let way = route(&venue, &wall, from, to, 0.5).expect("a way around");
        assert_eq!(*way.last().unwrap(), to);
        let mut at = from;
        for p in &way {
            assert!(
                segment_is_free(&venue, at, *p, &wall, 0.5),
                "{at:?} → {p:?}"
            );
            at = *p;
        }
        // Taut: a corner or two, not a grid staircase.
        assert!(way.len() <= 4, "{way:?}");
    }

    #[test]
    fn phone_camera_looks_ahead_and_stays_upright() {
        let venue = Venue::new(ScenePreset::Atrium, 2);
        let scene = venue.static_scene(0.0);
        let phone = PhoneTrace::new(&venue, &scene, 2, "week1");
        for k in 0..20 {
            let pose = phone.world_from_camera(k as f64 * 0.5);
            let forward = pose.rotation * Vector3::z();
            let down = pose.rotation * Vector3::y();
            assert!(forward.z.abs() < 0.4, "pitch within ±0.4 rad");
            assert!(down.z < -0.9, "camera y points down");
        }
    }
}
