//! Which part of a large static map a query is matched against: covisibility retrieval.
//! Brute-force matching costs (query features × map points) and, for float descriptors, a
//! similarity matrix of that size; past some tens of thousands of points it stops being
//! interactive. So a big map is searched in two steps:
//! 1. the query's strongest features are matched against a *summary* of the map — from every
//!    reference image its few points seen by the most images (the stable ones) — and each
//!    matched summary point votes for every image that observes it;
//! 2. the query is matched against every point of the best-voted images (the images that see
//!    what the query sees, and so their covisible points).
//!
//! Wrong coarse matches spread their votes over the whole map, right ones pile up on the few
//! images of the query's viewpoint, so the vote needs only a handful of right matches.
//!
//! Owns: the index and the candidate selection. Never: PnP, I/O.

use evsbox_vision::features::{Descriptors, MatchError};

/// Matches two descriptor sets: (query index, train index) pairs.
pub type SetMatcher<'a> =
    dyn Fn(&Descriptors, &Descriptors) -> Result<Vec<(u32, u32)>, MatchError> + 'a;

/// Knobs of the retrieval (`[optimizer]` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetrievalSettings {
    /// Maps with at most this many points are matched whole (retrieval only loses there).
    pub brute_force_max_points: usize,
    /// Summary points taken from each reference image.
    pub summary_per_image: usize,
    /// Strongest query features used for the vote.
    pub vote_features: usize,
    /// Best-voted images whose points are matched.
    pub images: usize,
}

impl Default for RetrievalSettings {
    fn default() -> Self {
        Self {
            brute_force_max_points: 60_000,
            summary_per_image: 16,
            vote_features: 400,
            images: 8,
        }
    }
}

impl RetrievalSettings {
    /// Checks ranges; the error names the configuration key.
    pub fn check(&self) -> Result<(), OutOfRange> {
        let ranges = [
            (
                "optimizer.retrieval_summary_per_image",
                self.summary_per_image,
                10_000,
            ),
            (
                "optimizer.retrieval_vote_features",
                self.vote_features,
                100_000,
            ),
            ("optimizer.retrieval_images", self.images, 1_000),
        ];
        for (key, value, most) in ranges {
            if value == 0 || value > most {
                return Err(OutOfRange {
                    key,
                    value,
                    allowed: format!("within 1..={most}"),
                });
            }
        }
        Ok(())
    }
}

/// A retrieval setting outside its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} = {value}: {allowed}")]
pub struct OutOfRange {
    /// The configuration key.
    pub key: &'static str,
    /// The value found.
    pub value: usize,
    /// What is allowed.
    pub allowed: String,
}

/// The covisibility index of one static layer.
#[derive(Debug, Clone)]
pub struct CovisibilityIndex {
    /// Points of the layer seen by each reference image.
    image_points: Vec<Vec<u32>>,
    /// Images seeing each layer point: `images_of[starts[p]..starts[p + 1]]`.
    starts: Vec<u32>,
    images_of: Vec<u32>,
    /// Layer indices of the summary points, and their descriptors in the same order.
    summary: Vec<u32>,
    summary_descriptors: Descriptors,
}

/// What one query is matched against.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidates {
    /// Layer indices, ascending.
    pub points: Vec<u32>,
    /// The images they came from, best-voted first, with their votes.
    pub images: Vec<(u32, u32)>,
}

impl CovisibilityIndex {
    /// Builds the index of a layer of `point_count` points whose descriptors are
    /// `descriptors`, from the layer points each reference image observes (indices out of
    /// range are ignored).
    pub fn build(
        descriptors: &Descriptors,
        mut image_points: Vec<Vec<u32>>,
        settings: &RetrievalSettings,
    ) -> Self {
        let point_count = descriptors.len();
        for points in &mut image_points {
            points.retain(|&p| (p as usize) < point_count);
            points.sort_unstable();
            points.dedup();
        }
        let mut counts = vec![0u32; point_count + 1];
        for points in &image_points {
            for &p in points {
                counts[p as usize + 1] += 1;
            }
        }
        let mut starts = counts;
        for i in 1..starts.len() {
            starts[i] += starts[i - 1];
        }
        let mut fill = starts.clone();
        let mut images_of = vec![0u32; starts[point_count] as usize];
        for (image, points) in image_points.iter().enumerate() {
            for &p in points {
                images_of[fill[p as usize] as usize] = image as u32;
                fill[p as usize] += 1;
            }
        }
        let seen_by = |p: u32| starts[p as usize + 1] - starts[p as usize];
        let mut in_summary = vec![false; point_count];
        let mut summary = Vec::new();
        for points in &image_points {
            let mut ranked: Vec<u32> = points.clone();
            // Ties by index, so the index is the same for the same map.
            ranked.sort_unstable_by_key(|&p| (std::cmp::Reverse(seen_by(p)), p));
            for p in ranked.into_iter().take(settings.summary_per_image) {
                if !in_summary[p as usize] {
                    in_summary[p as usize] = true;
                    summary.push(p);
                }
            }
        }
        let mut summary_descriptors = Descriptors::empty(descriptors.kind);
        for &p in &summary {
            summary_descriptors.push(descriptors.get(p as usize));
        }
        Self {
            image_points,
            starts,
            images_of,
            summary,
            summary_descriptors,
        }
    }

    /// Reference images.
    pub fn images(&self) -> usize {
        self.image_points.len()
    }

    /// Summary points.
    pub fn summary_len(&self) -> usize {
        self.summary.len()
    }

    /// The candidate points for a query: `strongest` are the query's descriptors to vote
    /// with, `matcher` matches two descriptor sets (query index, train index).
    pub fn candidates(
        &self,
        strongest: &Descriptors,
        settings: &RetrievalSettings,
        matcher: &SetMatcher<'_>,
    ) -> Result<Candidates, MatchError> {
        let coarse = matcher(strongest, &self.summary_descriptors)?;
        let mut votes = vec![0u32; self.image_points.len()];
        for &(_, s) in &coarse {
            let p = self.summary[s as usize] as usize;
            for &image in &self.images_of[self.starts[p] as usize..self.starts[p + 1] as usize] {
                votes[image as usize] += 1;
            }
        }
        let mut ranked: Vec<(u32, u32)> = votes
            .iter()
            .enumerate()
            .filter(|(_, &v)| v > 0)
            .map(|(i, &v)| (i as u32, v))
            .collect();
        ranked.sort_unstable_by_key(|&(i, v)| (std::cmp::Reverse(v), i));
        ranked.truncate(settings.images);
        let mut points: Vec<u32> = ranked
            .iter()
            .flat_map(|&(i, _)| self.image_points[i as usize].iter().copied())
            .collect();
        points.sort_unstable();
        points.dedup();
        Ok(Candidates {
            points,
            images: ranked,
        })
    }
}

/// The `n` descriptors of the strongest keypoints (by detector response), in that order,
/// with their indices in the full set.
pub fn strongest(
    responses: &[f32],
    descriptors: &Descriptors,
    n: usize,
) -> (Vec<u32>, Descriptors) {
    let mut order: Vec<u32> = (0..descriptors.len().min(responses.len()) as u32).collect();
    order.sort_unstable_by(|&a, &b| {
        responses[b as usize]
            .partial_cmp(&responses[a as usize])
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    order.truncate(n);
    (order.clone(), subset(descriptors, &order))
}

/// The descriptors at `indices`, in that order.
pub fn subset(descriptors: &Descriptors, indices: &[u32]) -> Descriptors {
    let mut out = Descriptors::empty(descriptors.kind);
    for &i in indices {
        out.push(descriptors.get(i as usize));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_vision::features::DescriptorMatcher;
    use evsbox_vision::features::{DescriptorKind, HammingMatcher};
    use rand::{Rng, SeedableRng};

    fn random_descriptors(n: usize, rng: &mut impl Rng) -> Descriptors {
        let mut d = Descriptors::empty(DescriptorKind::Orb);
        for _ in 0..n {
            let bytes: [u8; 32] = rng.random();
            d.push(&bytes);
        }
        d
    }

    fn hamming(q: &Descriptors, t: &Descriptors) -> Result<Vec<(u32, u32)>, MatchError> {
        Ok(HammingMatcher::default()
            .match_sets(q, t)?
            .iter()
            .map(|m| (m.query, m.train))
            .collect())
    }

    /// 200 images of 100 points each; neighbouring images share half their points.
    fn strip_map(rng: &mut impl Rng) -> (Descriptors, Vec<Vec<u32>>) {
        let descriptors = random_descriptors(200 * 50 + 50, rng);
        let images = (0..200u32)
            .map(|i| (i * 50..i * 50 + 100).collect())
            .collect();
        (descriptors, images)
    }

    #[test]
    fn the_vote_finds_the_images_that_see_what_the_query_sees() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (descriptors, images) = strip_map(&mut rng);
        let settings = RetrievalSettings {
            summary_per_image: 10,
            images: 3,
            ..RetrievalSettings::default()
        };
        let index = CovisibilityIndex::build(&descriptors, images, &settings);
        assert_eq!(index.images(), 200);
        assert!(index.summary_len() >= 1000 && index.summary_len() <= 2000);
        // The query sees image 120's points (6000..6100) and random clutter.
        let mut query = Descriptors::empty(DescriptorKind::Orb);
        for p in 6000..6100 {
            query.push(descriptors.get(p));
        }
        let clutter = random_descriptors(300, &mut rng);
        for i in 0..clutter.len() {
            query.push(clutter.get(i));
        }
        let found = index.candidates(&query, &settings, &hamming).unwrap();
        assert_eq!(found.images[0].0, 120, "{:?}", found.images);
        let best: Vec<u32> = found.images.iter().map(|&(i, _)| i).collect();
        assert!(best.contains(&119) && best.contains(&121), "{best:?}");
        assert!((6000..6100).all(|p| found.points.binary_search(&p).is_ok()));
        assert!(found.points.len() <= 300, "only three images' points");
    }

    #[test]
    fn a_query_of_nothing_in_the_map_gets_no_candidates() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (descriptors, images) = strip_map(&mut rng);
        let settings = RetrievalSettings::default();
        let index = CovisibilityIndex::build(&descriptors, images, &settings);
        let query = random_descriptors(200, &mut rng);
        let found = index.candidates(&query, &settings, &hamming).unwrap();
        assert!(found.points.len() <= 8 * 100);
        assert!(
            found.images.iter().all(|&(_, v)| v <= 2),
            "{:?}",
            found.images
        );
    }

    #[test]
    fn out_of_range_observations_are_ignored_and_strongest_orders_by_response() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let descriptors = random_descriptors(10, &mut rng);
        let index = CovisibilityIndex::build(
            &descriptors,
            vec![vec![0, 1, 99, 1], vec![2, 3]],
            &RetrievalSettings::default(),
        );
        assert_eq!(index.summary_len(), 4);
        let (order, subset) = strongest(&[0.1, 0.9, 0.5], &descriptors, 2);
        assert_eq!(order, vec![1, 2]);
        assert_eq!(subset.get(0), descriptors.get(1));
    }
}
