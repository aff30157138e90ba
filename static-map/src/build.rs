//! Building the static map from posed reference images (paper §5.3 steps i–iii): extract
//! features, match image pairs whose views overlap (ratio test, mutual nearest neighbours),
//! verify each match geometrically against the known poses, chain matches into tracks,
//! triangulate each track and keep it only with a small reprojection error in every view, a
//! sufficient triangulation angle and enough observations. Also gives imported COLMAP models
//! their per-point descriptors from the model's images.
//!
//! Owns: the build pipeline. Never: file formats (it returns a [`StaticMap`]).

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Point2, Point3, Quaternion, Translation3, UnitQuaternion};
use rayon::prelude::*;

use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{
    DescriptorKind, DescriptorMatcher, Descriptors, FeatureError, FeatureExtractor, Features,
    GrayImage, HammingMatcher, OrbExtractor,
};
use evsbox_vision::triangulation::{
    reprojection_error, triangulate, triangulation_angle_deg, View,
};
use evsbox_vision::xfeat::CosineMatcher;

use super::model::{Camera, Image, Observation, Point, StaticMap, TrackElement};

/// Knobs of `evsbox map build`.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Features per image.
    pub max_features: usize,
    /// Each image is matched with this many nearest posed images.
    pub neighbours: usize,
    /// A verified match / kept observation reprojects within this, px.
    pub max_reprojection_px: f64,
    /// Smallest triangulation angle of a kept point, degrees.
    pub min_angle_deg: f64,
    /// Fewest observations of a kept point.
    pub min_track: usize,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            max_features: 2000,
            neighbours: 8,
            max_reprojection_px: 2.0,
            min_angle_deg: 1.5,
            min_track: 3,
        }
    }
}

/// A posed reference image with its pixels.
pub struct PosedInput {
    /// File name (stored in the map).
    pub name: String,
    /// Its camera.
    pub camera: PinholeCamera,
    /// Ground-truth pose (world from camera).
    pub world_from_camera: Isometry3<f64>,
    /// Interleaved 8-bit RGB, `width * height * 3`.
    pub rgb: Vec<u8>,
}

/// What the build did, for the report.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BuildReport {
    /// Images.
    pub images: usize,
    /// Features extracted in all.
    pub features: usize,
    /// Image pairs matched.
    pub pairs: usize,
    /// Matches after the ratio/mutual test.
    pub matches: usize,
    /// Matches that agree with the poses.
    pub verified: usize,
    /// Tracks formed.
    pub tracks: usize,
    /// Points kept.
    pub points: usize,
    /// Mean reprojection error of the kept observations, px.
    pub mean_error_px: f64,
    /// The held-out check of the solver's claimed accuracy on this map (None: fewer than
    /// three reference images could be placed again), whose scale the map keeps.
    pub claims: Option<crate::claims::ClaimCheck>,
}

/// Why a map could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// Feature extraction failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// Inputs are unusable.
    #[error("{0}")]
    Input(String),
}

pub(crate) struct Union {
    pub(crate) parent: Vec<usize>,
}

impl Union {
    pub(crate) fn find(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }

    pub(crate) fn join(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb)] = ra.min(rb);
        }
    }
}

/// The features of one input by `extractor`.
fn extract_one(
    input: &PosedInput,
    extractor: &mut dyn FeatureExtractor,
) -> Result<Features, BuildError> {
    let gray = evsbox_vision::features::rgb_to_gray(&input.rgb);
    let image = GrayImage::new(
        input.camera.width as usize,
        input.camera.height as usize,
        &gray,
    )?;
    Ok(extractor.extract(&image)?)
}

fn extract_all(inputs: &[PosedInput], max_features: usize) -> Result<Vec<Features>, BuildError> {
    inputs
        .par_iter()
        .map(|input| extract_one(input, &mut OrbExtractor::new(max_features)?))
        .collect()
}

/// Builds a map of ORB features from `inputs`; `progress(done, total)` per image pair.
pub fn build(
    inputs: &[PosedInput],
    options: &BuildOptions,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<(StaticMap, BuildReport), BuildError> {
    build_with(inputs, options, None, progress)
}

/// Builds a map from `inputs` with the features of `extractor`. ORB (or None) extracts on
/// every core with `options.max_features` per image; a learned extractor holds one inference
/// session and runs image after image. The map's descriptor kind is the extractor's: phone
/// queries must use the same.
pub fn build_with(
    inputs: &[PosedInput],
    options: &BuildOptions,
    extractor: Option<&mut dyn FeatureExtractor>,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<(StaticMap, BuildReport), BuildError> {
    if inputs.len() < 2 {
        return Err(BuildError::Input(format!(
            "{} posed image(s): a map needs at least 2",
            inputs.len()
        )));
    }
    for input in inputs {
        let (w, h) = (input.camera.width as usize, input.camera.height as usize);
        if input.rgb.len() != w * h * 3 {
            return Err(BuildError::Input(format!(
                "{}: {} bytes of RGB for a {w}×{h} camera",
                input.name,
                input.rgb.len()
            )));
        }
    }
    progress("extracting features", 0, inputs.len() as u64);
    let features = match extractor {
        // SIFT, like ORB, runs in OpenCV with no shared session: one extractor per image, on
        // every core.
        Some(extractor) if extractor.kind() == DescriptorKind::Sift => inputs
            .par_iter()
            .map(|input| {
                extract_one(
                    input,
                    &mut evsbox_vision::sift::SiftExtractor::new(options.max_features)?,
                )
            })
            .collect::<Result<Vec<_>, _>>()?,
        Some(extractor) if extractor.kind() != DescriptorKind::Orb => {
            let mut all = Vec::with_capacity(inputs.len());
            for (k, input) in inputs.iter().enumerate() {
                all.push(extract_one(input, &mut *extractor)?);
                progress("extracting features", k as u64 + 1, inputs.len() as u64);
            }
            all
        }
        _ => extract_all(inputs, options.max_features)?,
    };
    let kind = features
        .first()
        .map_or(DescriptorKind::Orb, |f| f.descriptors.kind);
    let mut report = BuildReport {
        images: inputs.len(),
        features: features.iter().map(|f| f.keypoints.len()).sum(),
        ..BuildReport::default()
    };
    let poses: Vec<Isometry3<f64>> = inputs
        .iter()
        .map(|i| i.world_from_camera.inverse())
        .collect();
    // Pairs: each image with its nearest neighbours that look the same way (±75°).
    let mut pairs = Vec::new();
    for i in 0..inputs.len() {
        let ci = inputs[i].world_from_camera.translation.vector;
        let zi = inputs[i].world_from_camera.rotation * nalgebra::Vector3::z();
        let mut near: Vec<(f64, usize)> = (0..inputs.len())
            .filter(|&j| j != i)
            .filter(|&j| {
                (inputs[j].world_from_camera.rotation * nalgebra::Vector3::z()).dot(&zi) > 0.25
            })
            .map(|j| {
                (
                    (inputs[j].world_from_camera.translation.vector - ci).norm(),
                    j,
                )
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, j) in near.iter().take(options.neighbours) {
            pairs.push((i.min(j), i.max(j)));
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    report.pairs = pairs.len();
    let total = pairs.len() as u64;
    let matched: Vec<(usize, Vec<(usize, usize)>)> = pairs
        .par_iter()
        .map(|&(i, j)| {
            let (a, b) = (&features[i].descriptors, &features[j].descriptors);
            let matches = match kind {
                DescriptorKind::Orb => HammingMatcher::default().match_sets(a, b),
                DescriptorKind::XFeat | DescriptorKind::Sift => {
                    CosineMatcher::for_kind(kind).match_sets(a, b)
                }
            }
            .unwrap_or_default();
            let mut kept = Vec::new();
            for m in &matches {
                let (a, b) = (
                    features[i].keypoints[m.query as usize],
                    features[j].keypoints[m.train as usize],
                );
                let views = [
                    View {
                        camera: &inputs[i].camera,
                        camera_from_world: &poses[i],
                        pixel: Point2::new(a.x as f64, a.y as f64),
                    },
                    View {
                        camera: &inputs[j].camera,
                        camera_from_world: &poses[j],
                        pixel: Point2::new(b.x as f64, b.y as f64),
                    },
                ];
                let ok = triangulate(&views).is_some_and(|p| {
                    views.iter().all(|v| {
                        reprojection_error(&p, v).is_some_and(|e| e < options.max_reprojection_px)
                    })
                });
                if ok {
                    kept.push((m.query as usize, m.train as usize));
                }
            }
            (matches.len(), kept)
        })
        .collect();
    report.matches = matched.iter().map(|(n, _)| n).sum();
    progress("matching pairs", total, total);
    // Tracks: union of verified matches over (image, keypoint) nodes.
    let offsets: Vec<usize> = features
        .iter()
        .scan(0, |acc, f| {
            let start = *acc;
            *acc += f.keypoints.len();
            Some(start)
        })
        .collect();
    let nodes: usize = features.iter().map(|f| f.keypoints.len()).sum();
    let mut union = Union {
        parent: (0..nodes).collect(),
    };
    for (&(i, j), (_, kept)) in pairs.iter().zip(&matched) {
        report.verified += kept.len();
        for &(a, b) in kept {
            union.join(offsets[i] + a, offsets[j] + b);
        }
    }
    let mut groups: HashMap<usize, Vec<(usize, usize)>> = HashMap::new();
    for (image, f) in features.iter().enumerate() {
        for k in 0..f.keypoints.len() {
            let root = union.find(offsets[image] + k);
            groups.entry(root).or_default().push((image, k));
        }
    }
    let mut tracks: Vec<Vec<(usize, usize)>> =
        groups.into_values().filter(|m| m.len() >= 2).collect();
    tracks.sort();
    report.tracks = tracks.len();

    let mut map = StaticMap {
        descriptor_kind: Some(kind),
        ..StaticMap::empty()
    };
    // One COLMAP camera per distinct intrinsics.
    let mut camera_ids: Vec<(PinholeCamera, u32)> = Vec::new();
    let mut image_camera = Vec::new();
    for input in inputs {
        let id = match camera_ids.iter().find(|(c, _)| *c == input.camera) {
            Some(&(_, id)) => id,
            None => {
                let id = camera_ids.len() as u32 + 1;
                camera_ids.push((input.camera, id));
                // COLMAP puts pixel centres at +0.5; evsbox (OpenCV) at integers.
                let (model, mut params) =
                    evsbox_vision::colmap_camera::colmap_from_camera(&input.camera);
                params[2] += 0.5;
                params[3] += 0.5;
                map.cameras.push(Camera {
                    id,
                    model,
                    width: input.camera.width as u64,
                    height: input.camera.height as u64,
                    params,
                });
                id
            }
        };
        image_camera.push(id);
    }
    let mut observations: Vec<Vec<Observation>> = features
        .iter()
        .map(|f| {
            f.keypoints
                .iter()
                // COLMAP puts pixel centres at +0.5; evsbox (OpenCV) at integers.
                .map(|k| Observation {
                    x: k.x as f64 + 0.5,
                    y: k.y as f64 + 0.5,
                    point3d_id: None,
                })
                .collect()
        })
        .collect();
    let mut error_sum = 0.0;
    let mut error_count = 0usize;
    for members in &tracks {
        // One observation per image: a track that reaches the same image twice is ambiguous.
        let mut seen = std::collections::HashSet::new();
        if !members.iter().all(|(image, _)| seen.insert(*image)) {
            continue;
        }
        let views: Vec<View> = members
            .iter()
            .map(|&(image, k)| {
                let kp = features[image].keypoints[k];
                View {
                    camera: &inputs[image].camera,
                    camera_from_world: &poses[image],
                    pixel: Point2::new(kp.x as f64, kp.y as f64),
                }
            })
            .collect();
        let Some(mut point) = triangulate(&views) else {
            continue;
        };
        // Drop the worst observation while any is off, then re-triangulate.
        let mut kept: Vec<usize> = (0..views.len()).collect();
        loop {
            let errors: Vec<f64> = kept
                .iter()
                .map(|&v| reprojection_error(&point, &views[v]).unwrap_or(f64::INFINITY))
                .collect();
            let (worst, &e) = match errors.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) {
                Some(w) => w,
                None => break,
            };
            if e <= options.max_reprojection_px || kept.len() <= options.min_track {
                break;
            }
            kept.remove(worst);
            let subset: Vec<View> = kept.iter().map(|&v| views[v]).collect();
            match triangulate(&subset) {
                Some(p) => point = p,
                None => break,
            }
        }
        let subset: Vec<View> = kept.iter().map(|&v| views[v]).collect();
        let errors: Vec<f64> = subset
            .iter()
            .map(|v| reprojection_error(&point, v).unwrap_or(f64::INFINITY))
            .collect();
        if kept.len() < options.min_track
            || errors.iter().any(|&e| e > options.max_reprojection_px)
            || triangulation_angle_deg(&point, &subset) < options.min_angle_deg
        {
            continue;
        }
        let id = map.points.len() as u64 + 1;
        let mean_error = errors.iter().sum::<f64>() / errors.len() as f64;
        error_sum += errors.iter().sum::<f64>();
        error_count += errors.len();
        let members: Vec<(usize, usize)> = kept.iter().map(|&v| members[v]).collect();
        for &(image, k) in &members {
            observations[image][k].point3d_id = Some(id);
        }
        // Colour: from the first observation's pixel.
        let (image, k) = members[0];
        let kp = features[image].keypoints[k];
        let w = inputs[image].camera.width as usize;
        let (x, y) = (
            (kp.x.round() as usize).min(w - 1),
            (kp.y.round() as usize).min(inputs[image].camera.height as usize - 1),
        );
        let px = &inputs[image].rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
        map.points.push(Point {
            id,
            xyz: [point.x, point.y, point.z],
            rgb: [px[0], px[1], px[2]],
            error: mean_error,
            track: members
                .iter()
                .map(|&(image, k)| TrackElement {
                    image_id: image as u32 + 1,
                    point2d_idx: k as u32,
                })
                .collect(),
        });
        map.descriptors.extend_from_slice(&representative(
            kind,
            &members
                .iter()
                .map(|&(image, k)| features[image].descriptors.get(k))
                .collect::<Vec<_>>(),
        ));
    }
    for (index, input) in inputs.iter().enumerate() {
        let cfw = poses[index];
        let q = cfw.rotation.quaternion();
        let t = cfw.translation.vector;
        map.images.push(Image {
            id: index as u32 + 1,
            qvec: [q.w, q.i, q.j, q.k],
            tvec: [t.x, t.y, t.z],
            camera_id: image_camera[index],
            name: input.name.clone(),
            observations: std::mem::take(&mut observations[index]),
        });
    }
    report.points = map.points.len();
    report.mean_error_px = if error_count > 0 {
        error_sum / error_count as f64
    } else {
        0.0
    };
    progress("checking claimed accuracy on held-out images", 0, 1);
    report.claims = crate::claims::calibrate(&mut map, &Default::default());
    progress("checking claimed accuracy on held-out images", 1, 1);
    Ok((map, report))
}

/// A track's one descriptor: the medoid (ORB, by Hamming distance) or, for the unit-vector
/// kinds (XFeat, SIFT), the member most similar to all the others (largest summed cosine
/// similarity).
pub(crate) fn representative(kind: DescriptorKind, descriptors: &[&[u8]]) -> Vec<u8> {
    match kind {
        DescriptorKind::Orb => medoid(descriptors),
        DescriptorKind::XFeat | DescriptorKind::Sift => {
            let floats = |d: &[u8]| -> Vec<f32> {
                d.chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect()
            };
            let all: Vec<Vec<f32>> = descriptors.iter().map(|d| floats(d)).collect();
            let similarity =
                |a: &[f32], b: &[f32]| -> f32 { a.iter().zip(b).map(|(x, y)| x * y).sum() };
            (0..all.len())
                .max_by(|&a, &b| {
                    let sa: f32 = all.iter().map(|o| similarity(&all[a], o)).sum();
                    let sb: f32 = all.iter().map(|o| similarity(&all[b], o)).sum();
                    sa.total_cmp(&sb)
                })
                .map(|k| descriptors[k].to_vec())
                .unwrap_or_default()
        }
    }
}

/// The descriptor with the smallest summed Hamming distance to the others.
fn medoid(descriptors: &[&[u8]]) -> Vec<u8> {
    let distance = evsbox_vision::features::hamming_bits;
    descriptors
        .iter()
        .min_by_key(|a| descriptors.iter().map(|b| distance(a, b)).sum::<u32>())
        .map(|d| d.to_vec())
        .unwrap_or_default()
}

/// World-from-camera of a COLMAP image.
pub fn image_world_from_camera(image: &Image) -> Isometry3<f64> {
    let [w, x, y, z] = image.qvec;
    let cfw = Isometry3::from_parts(
        Translation3::new(image.tvec[0], image.tvec[1], image.tvec[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    );
    cfw.inverse()
}

/// Gives every point of an imported model a descriptor: ORB is detected in each of the model's
/// images (found under `images_dir` by name), each observation takes the descriptor of the
/// nearest detection within 2 px, and a point takes the medoid of its observations'
/// descriptors. Points with none are dropped (returned count), so every point of the map can be
/// matched. Images that cannot be read are reported and skipped.
pub fn attach_descriptors(
    map: &mut StaticMap,
    images_dir: &Path,
    max_features: usize,
    warn: &mut dyn FnMut(String),
) -> Result<usize, BuildError> {
    let mut per_observation: HashMap<(u32, u32), Vec<u8>> = HashMap::new();
    for image in &map.images {
        let path = images_dir.join(&image.name);
        let decoded = std::fs::read(&path)
            .map_err(|e| e.to_string())
            .and_then(|bytes| {
                evsbox_vision::image_codec::decode_gray(&bytes).map_err(|e| e.to_string())
            });
        let gray = match decoded {
            Ok(gray) => gray,
            Err(why) => {
                warn(format!(
                    "{}: cannot be read ({why}); its observations get no descriptor",
                    path.display()
                ));
                continue;
            }
        };
        let (w, h, pixels) = (gray.width as usize, gray.height as usize, gray.pixels);
        let features = OrbExtractor::new(max_features)?.extract(&GrayImage::new(w, h, &pixels)?)?;
        for (idx, o) in image.observations.iter().enumerate() {
            if o.point3d_id.is_none() {
                continue;
            }
            let (x, y) = ((o.x - 0.5) as f32, (o.y - 0.5) as f32);
            let nearest = features
                .keypoints
                .iter()
                .enumerate()
                .map(|(i, k)| (i, (k.x - x).powi(2) + (k.y - y).powi(2)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, d2)) = nearest {
                if d2 <= 4.0 {
                    per_observation
                        .insert((image.id, idx as u32), features.descriptors.get(i).to_vec());
                }
            }
        }
    }
    let mut kept = Vec::new();
    let mut descriptors = Descriptors::empty(DescriptorKind::Orb);
    let mut dropped = 0;
    for point in std::mem::take(&mut map.points) {
        let found: Vec<&[u8]> = point
            .track
            .iter()
            .filter_map(|t| {
                per_observation
                    .get(&(t.image_id, t.point2d_idx))
                    .map(|d| d.as_slice())
            })
            .collect();
        if found.is_empty() {
            dropped += 1;
            continue;
        }
        descriptors.push(&medoid(&found));
        kept.push(point);
    }
    let kept_ids: std::collections::HashSet<u64> = kept.iter().map(|p| p.id).collect();
    for image in &mut map.images {
        for o in &mut image.observations {
            if o.point3d_id.is_some_and(|id| !kept_ids.contains(&id)) {
                o.point3d_id = None;
            }
        }
    }
    map.points = kept;
    map.descriptor_kind = Some(DescriptorKind::Orb);
    map.descriptors = descriptors.data;
    Ok(dropped)
}

/// A point of the map in the world frame.
pub fn point_of(p: &Point) -> Point3<f64> {
    Point3::new(p.xyz[0], p.xyz[1], p.xyz[2])
}

/// Reads an image file (PNG or JPEG, EXIF orientation applied) as interleaved 8-bit RGB.
pub fn load_rgb(path: &Path) -> Result<(u32, u32, Vec<u8>), BuildError> {
    let unreadable = |why: String| {
        BuildError::Input(format!(
            "{}: cannot be read as an image: {why}",
            path.display()
        ))
    };
    let bytes = std::fs::read(path).map_err(|e| unreadable(e.to_string()))?;
    let rgb =
        evsbox_vision::image_codec::decode_rgb(&bytes).map_err(|e| unreadable(e.to_string()))?;
    Ok((rgb.width, rgb.height, rgb.pixels))
}
