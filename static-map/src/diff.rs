//! `evsbox map diff V1 V2`: what a refresh changed between two versions of a map — points
//! added, re-described (a descriptor changed under some lighting) and retired, in all and per
//! floor region (squares of the map's x–y plane; z is up in the map frame).
//!
//! Owns: comparing two maps by point id. Never: files or the store.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;

use crate::model::{Appearance, StaticMap};

/// Changes in one floor square.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RegionDiff {
    /// The square's lower x, m.
    pub x_m: f64,
    /// The square's lower y, m.
    pub y_m: f64,
    /// Points only in the second map.
    pub added: usize,
    /// Points in both whose descriptor differs under some lighting.
    pub redescribed: usize,
    /// Points only in the first map.
    pub retired: usize,
}

/// What changed from one map to another.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MapDiff {
    /// First map's version.
    pub from_version: u64,
    /// Second map's version.
    pub to_version: u64,
    /// Points of the first map.
    pub from_points: usize,
    /// Points of the second map.
    pub to_points: usize,
    /// Points only in the second.
    pub added: usize,
    /// Points in both with another descriptor under some lighting.
    pub redescribed: usize,
    /// Points in both that moved by more than 1 mm.
    pub moved: usize,
    /// Points only in the first.
    pub retired: usize,
    /// Squares with any change, by x then y.
    pub regions: Vec<RegionDiff>,
    /// The squares' side, m.
    pub region_m: f64,
}

/// The changes from `from` to `to`, by point id, in squares of `region_m` (> 0).
pub fn diff(from: &StaticMap, to: &StaticMap, region_m: f64) -> MapDiff {
    let region_m = if region_m.is_finite() && region_m > 0.0 {
        region_m
    } else {
        5.0
    };
    let square = |xyz: [f64; 3]| {
        (
            (xyz[0] / region_m).floor() as i64,
            (xyz[1] / region_m).floor() as i64,
        )
    };
    let index = |map: &StaticMap| -> HashMap<u64, usize> {
        map.points
            .iter()
            .enumerate()
            .map(|(i, p)| (p.id, i))
            .collect()
    };
    let (in_from, in_to) = (index(from), index(to));
    let mut out = MapDiff {
        from_version: from.version,
        to_version: to.version,
        from_points: from.points.len(),
        to_points: to.points.len(),
        region_m,
        ..MapDiff::default()
    };
    let mut regions: BTreeMap<(i64, i64), RegionDiff> = BTreeMap::new();
    fn region(
        regions: &mut BTreeMap<(i64, i64), RegionDiff>,
        (x, y): (i64, i64),
        side: f64,
    ) -> &mut RegionDiff {
        regions.entry((x, y)).or_insert_with(|| RegionDiff {
            x_m: x as f64 * side,
            y_m: y as f64 * side,
            ..RegionDiff::default()
        })
    }
    for (i, p) in from.points.iter().enumerate() {
        match in_to.get(&p.id) {
            None => {
                out.retired += 1;
                region(&mut regions, square(p.xyz), region_m).retired += 1;
            }
            Some(&j) => {
                let q = &to.points[j];
                let moved = (0..3).any(|k| (p.xyz[k] - q.xyz[k]).abs() > 1e-3);
                out.moved += usize::from(moved);
                let changed = from.descriptor_kind != to.descriptor_kind
                    || Appearance::ALL
                        .iter()
                        .any(|&c| from.descriptor_under(c, i) != to.descriptor_under(c, j));
                if changed {
                    out.redescribed += 1;
                    region(&mut regions, square(q.xyz), region_m).redescribed += 1;
                }
            }
        }
    }
    for p in &to.points {
        if !in_from.contains_key(&p.id) {
            out.added += 1;
            region(&mut regions, square(p.xyz), region_m).added += 1;
        }
    }
    out.regions = regions.into_values().collect();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{AppearanceSet, Point};
    use evsbox_vision::features::DescriptorKind;

    fn point(id: u64, x: f64) -> Point {
        Point {
            id,
            xyz: [x, 0.5, 1.0],
            rgb: [0; 3],
            error: 0.0,
            track: Vec::new(),
        }
    }

    #[test]
    fn added_redescribed_and_retired_points_are_counted_per_square() {
        let mut a = StaticMap {
            descriptor_kind: Some(DescriptorKind::Orb),
            ..StaticMap::empty()
        };
        for (id, x) in [(1, 0.5), (2, 1.5), (3, 7.0)] {
            a.points.push(point(id, x));
            a.descriptors.extend_from_slice(&[id as u8; 32]);
        }
        let mut b = a.clone();
        b.version = 2;
        // Point 3 retired, point 4 added at x = 6, point 2 gets a night look.
        b.points.remove(2);
        b.descriptors.truncate(64);
        b.points.push(point(4, 6.0));
        b.descriptors.extend_from_slice(&[4; 32]);
        let mut night = b.descriptors.clone();
        night[32] = 99;
        b.appearances.push(AppearanceSet {
            condition: Appearance::Night,
            descriptors: night,
        });
        let d = diff(&a, &b, 5.0);
        assert_eq!((d.added, d.redescribed, d.retired, d.moved), (1, 1, 1, 0));
        assert_eq!((d.from_version, d.to_version), (1, 2));
        let squares: Vec<(f64, usize, usize, usize)> = d
            .regions
            .iter()
            .map(|r| (r.x_m, r.added, r.redescribed, r.retired))
            .collect();
        assert_eq!(squares, vec![(0.0, 0, 1, 0), (5.0, 1, 0, 1)]);
        assert_eq!(diff(&a, &a, 5.0).regions, Vec::new());
    }
}
