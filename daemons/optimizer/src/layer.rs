//! The points of one map layer as the optimizer matches against them: positions,
//! covariances, descriptors, and the covisibility index of a large static layer.
//!
//! Owns: the layer type and building it from a static map file. Never: matching or PnP
//! (`localize.rs`, `guided.rs` use it; it uses neither, so they do not depend on each other).

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::{Matrix3, Point3};

use evsbox_vision::features::{DescriptorKind, Descriptors};

use crate::retrieval::{CovisibilityIndex, RetrievalSettings};

/// Points of one map layer with their descriptors.
#[derive(Debug, Clone)]
pub struct LayerPoints {
    /// World positions, m.
    pub positions: Vec<Point3<f64>>,
    /// Covariances, m² (zero for static points).
    pub covariances: Vec<Matrix3<f64>>,
    /// One descriptor per point.
    pub descriptors: Descriptors,
    /// A lifelong static map's other appearances (night, …): each a full set aligned with
    /// `descriptors`. Matching takes, for each query feature, the best over all sets; empty
    /// for dynamic layers and for maps that were never refreshed.
    pub appearances: Vec<Descriptors>,
    /// Which reference images see which points, for maps too large to match whole (static
    /// layers above [`RetrievalSettings::brute_force_max_points`]).
    pub covisibility: Option<Arc<CovisibilityIndex>>,
    /// How much a pose fitted to this layer widens the solver's claimed σ: the static map's
    /// own held-out measure (`evsbox_static_map::claims`), 1 for dynamic layers.
    pub claim_scale: f64,
}

impl LayerPoints {
    /// The static layer of a map file: every point with its descriptor, no covariance, and
    /// its covisibility index when the map is larger than retrieval's brute-force limit.
    pub fn from_static_map(
        map: &evsbox_static_map::MappedMap,
        retrieval: &RetrievalSettings,
    ) -> Option<Self> {
        let kind = map.descriptor_kind()?;
        let mut layer = Self::empty(kind);
        layer.claim_scale = map.claim_scale();
        let sets = map.appearances();
        layer.appearances = vec![Descriptors::empty(kind); sets.len()];
        let n = kind.bytes();
        let mut layer_index_of_id = HashMap::new();
        for (i, p) in map.points().iter().enumerate() {
            let d = map.descriptor(i);
            if d.len() == n {
                layer_index_of_id.insert(p.id, layer.positions.len() as u32);
                layer
                    .positions
                    .push(Point3::new(p.xyz[0], p.xyz[1], p.xyz[2]));
                layer.covariances.push(Matrix3::zeros());
                layer.descriptors.push(d);
                for ((_, bytes), set) in sets.iter().zip(&mut layer.appearances) {
                    set.push(bytes.get(i * n..(i + 1) * n).unwrap_or(d));
                }
            }
        }
        if layer.len() > retrieval.brute_force_max_points {
            let observations = map.observations();
            let image_points: Vec<Vec<u32>> = map
                .images()
                .iter()
                .map(|image| {
                    let start = (image.observations_start as usize).min(observations.len());
                    let end = start
                        .saturating_add(image.observations_len as usize)
                        .min(observations.len());
                    observations[start..end]
                        .iter()
                        .filter(|o| o.point3d_id >= 0)
                        .filter_map(|o| layer_index_of_id.get(&(o.point3d_id as u64)).copied())
                        .collect()
                })
                .collect();
            layer.covisibility = Some(Arc::new(CovisibilityIndex::build(
                &layer.descriptors,
                image_points,
                retrieval,
            )));
        }
        Some(layer)
    }

    /// Adds a point whose covariance is stored as an upper triangle, when its descriptor is
    /// of the layer's kind and size.
    fn push_stored(
        &mut self,
        position: [f64; 3],
        covariance: [f32; 6],
        descriptor_kind: u32,
        descriptor: &[u8],
    ) {
        let kind = self.descriptors.kind;
        if descriptor_kind != kind as u32 || descriptor.len() != kind.bytes() {
            return;
        }
        self.positions.push(Point3::from(position));
        self.covariances
            .push(evsbox_vision::depth::from_upper_triangle(&covariance));
        self.descriptors.push(descriptor);
    }

    /// A dynamic layer from DynamicFeatures of `kind` (others are left out).
    pub fn from_dynamic(
        features: &[evsbox_schemas::depth_to_mapserver::DynamicFeature],
        kind: DescriptorKind,
    ) -> Self {
        let mut layer = Self::empty(kind);
        for f in features {
            let len = (f.descriptor_len as usize).min(f.descriptor.len());
            layer.push_stored(
                f.position,
                f.covariance,
                f.descriptor_kind,
                &f.descriptor[..len],
            );
        }
        layer
    }

    /// The dynamic and scene-update points of a mapserver snapshot of `kind`.
    pub fn from_map_points(
        points: &[evsbox_schemas::optimizer_to_mapserver::MapPoint],
        kind: DescriptorKind,
    ) -> Self {
        let mut layer = Self::empty(kind);
        for p in points {
            let len = (p.descriptor_len as usize).min(p.descriptor.len());
            layer.push_stored(
                p.position,
                p.covariance,
                p.descriptor_kind,
                &p.descriptor[..len],
            );
        }
        layer
    }

    /// An empty layer of `kind`.
    pub fn empty(kind: DescriptorKind) -> Self {
        Self {
            positions: Vec::new(),
            covariances: Vec::new(),
            descriptors: Descriptors::empty(kind),
            appearances: Vec::new(),
            covisibility: None,
            claim_scale: 1.0,
        }
    }

    /// The points `picked` (indices into this layer), in that order, with their appearances.
    pub fn subset(&self, picked: &[u32]) -> Self {
        let take = |set: &Descriptors| crate::retrieval::subset(set, picked);
        Self {
            positions: picked.iter().map(|&i| self.positions[i as usize]).collect(),
            covariances: picked
                .iter()
                .map(|&i| self.covariances[i as usize])
                .collect(),
            descriptors: take(&self.descriptors),
            appearances: self.appearances.iter().map(take).collect(),
            covisibility: None,
            claim_scale: self.claim_scale,
        }
    }

    /// Every descriptor set: the built one, then each appearance.
    pub fn descriptor_sets(&self) -> impl Iterator<Item = &Descriptors> {
        std::iter::once(&self.descriptors).chain(&self.appearances)
    }

    /// Points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// No points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
}
