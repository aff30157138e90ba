//! The event image of one exposure: polarity-signed counts (ON +1, OFF −1) and unsigned counts
//! per pixel of the 1280×720 sensor, accumulated from the events of a time window, plus the
//! Gaussian blur of paper §4.3 (kernel none/3/5/7/9, Table 4) applied to the signed image.
//!
//! Owns: accumulation and the separable blur (reflect-101 borders and σ as OpenCV derives it
//! from the kernel size, so the result matches `cv::GaussianBlur`). Never: allocates per
//! frame once its buffers exist.

use evsbox_schemas::capture_to_preprocess::PackedEvent;

/// Per-pixel images of one window.
#[derive(Debug, Clone)]
pub struct EventImage {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// ON minus OFF events per pixel (filled by [`EventImage::finish`]).
    pub signed: Vec<f32>,
    /// OFF count in the low byte, ON count in the high byte (each saturating at 255): one add
    /// per event, no branch on polarity, and a 1.8 MB image that stays in cache far better
    /// than two wider ones (random writes dominate the cost of accumulation).
    pub on_off: Vec<u16>,
    /// Events accumulated.
    pub events: u64,
    scratch: Vec<f32>,
}

impl EventImage {
    /// Zeroed images for a `width`×`height` sensor.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            signed: vec![0.0; width * height],
            on_off: vec![0; width * height],
            events: 0,
            scratch: vec![0.0; width * height],
        }
    }

    /// Clears for the next window.
    pub fn clear(&mut self) {
        self.on_off.fill(0);
        self.events = 0;
    }

    /// Events at pixel `i` (ON + OFF).
    pub fn count(&self, i: usize) -> u32 {
        let v = self.on_off[i] as u32;
        (v & 0xFF) + (v >> 8)
    }

    /// Adds the CD events among `events` whose time `base_t_us + dt_us` lies in
    /// [`begin_us`, `end_us`). Events of a chunk are in time order, so the window is found
    /// by binary search and the loop body has no time test.
    pub fn accumulate(
        &mut self,
        base_t_us: u64,
        events: &[PackedEvent],
        begin_us: u64,
        end_us: u64,
    ) {
        let rel = |t: u64| t.saturating_sub(base_t_us).min(u32::MAX as u64 + 1);
        let (from, to) = (rel(begin_us), rel(end_us));
        let start = events.partition_point(|e| (e.dt_us as u64) < from);
        let stop = events.partition_point(|e| (e.dt_us as u64) < to);
        let (w, h) = (self.width, self.height);
        let mut added = 0u64;
        for e in &events[start..stop] {
            // bit 15 of y marks a trigger, bit 15 of x the polarity (see PackedEvent)
            let (x_pol, y_kind) = e.packed_xy();
            let (x, y) = ((x_pol & 0x7FFF) as usize, y_kind as usize);
            if x >= w || y >= h {
                continue; // triggers land here too: their y has bit 15 set
            }
            let shift = (x_pol >> 15) * 8;
            let cell = &mut self.on_off[y * w + x];
            // saturating per half without a branch: a full half adds nothing
            *cell += (((*cell >> shift) & 0xFF != 0xFF) as u16) << shift;
            added += 1;
        }
        self.events += added;
    }

    /// Turns the counts into the signed image (no blur).
    pub fn finish(&mut self) {
        for (s, &v) in self.signed.iter_mut().zip(&self.on_off) {
            *s = (v >> 8) as f32 - (v & 0xFF) as f32;
        }
    }

    /// Fills the signed image from the counts and blurs it with a `kernel`×`kernel` Gaussian
    /// (0 = none).
    pub fn finish_blurred(&mut self, kernel: usize) {
        self.finish();
        self.blur(kernel);
    }

    /// Moves the counts through an undistortion map (see `evsbox_vision::undistort`) before
    /// [`EventImage::finish`]: nearest-pixel, so counts stay counts.
    pub fn undistort(&mut self, map: &[u32]) {
        let src = std::mem::take(&mut self.on_off);
        let mut dst = vec![0u16; src.len()];
        evsbox_vision::undistort::apply_map(map, &src, &mut dst, 0);
        self.on_off = dst;
    }

    /// Blurs the signed image in place with a `kernel`×`kernel` Gaussian (0 = none).
    pub fn blur(&mut self, kernel: usize) {
        if kernel <= 1 {
            return;
        }
        let weights = gaussian_kernel(kernel);
        blur_rows(
            &self.signed,
            &mut self.scratch,
            self.width,
            self.height,
            &weights,
        );
        blur_columns(
            &self.scratch,
            &mut self.signed,
            self.width,
            self.height,
            &weights,
        );
    }
}

/// OpenCV's Gaussian for kernel size `k` with σ = 0.3·((k−1)·0.5 − 1) + 0.8, normalized.
pub fn gaussian_kernel(k: usize) -> Vec<f32> {
    // OpenCV uses fixed tables for k ≤ 9 when σ is derived from the size (measured against
    // OpenCV 4.6 in tests/blur_matches_opencv.rs); the formula serves larger kernels.
    let fixed: Option<&[f32]> = match k {
        1 => Some(&[1.0]),
        3 => Some(&[0.25, 0.5, 0.25]),
        5 => Some(&[0.0625, 0.25, 0.375, 0.25, 0.0625]),
        7 => Some(&[
            0.03125, 0.109375, 0.21875, 0.28125, 0.21875, 0.109375, 0.03125,
        ]),
        9 => Some(&[
            4.0 / 256.0,
            13.0 / 256.0,
            30.0 / 256.0,
            51.0 / 256.0,
            60.0 / 256.0,
            51.0 / 256.0,
            30.0 / 256.0,
            13.0 / 256.0,
            4.0 / 256.0,
        ]),
        _ => None,
    };
    if let Some(f) = fixed {
        return f.to_vec();
    }
    let sigma = 0.3 * ((k as f64 - 1.0) * 0.5 - 1.0) + 0.8;
    let half = (k / 2) as f64;
    let raw: Vec<f64> = (0..k)
        .map(|i| (-((i as f64 - half).powi(2)) / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = raw.iter().sum();
    raw.iter().map(|v| (v / sum) as f32).collect()
}

/// Reflect-101 index (…, 2, 1, | 0, 1, 2, …, n−1, | n−2, …).
#[inline]
fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * (n - 1) - i };
    }
    i as usize
}

fn blur_rows(src: &[f32], dst: &mut [f32], w: usize, h: usize, k: &[f32]) {
    let r = k.len() / 2;
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        let out = &mut dst[y * w..(y + 1) * w];
        // borders with reflection, interior without bounds logic so it vectorizes
        for x in (0..r.min(w)).chain(w.saturating_sub(r).max(r.min(w))..w) {
            let mut acc = 0.0;
            for (j, kj) in k.iter().enumerate() {
                acc += kj * row[reflect101(x as isize + j as isize - r as isize, w)];
            }
            out[x] = acc;
        }
        if w > 2 * r {
            // interior: one contiguous multiply-add per tap over shifted slices (vectorizes)
            let interior = &mut out[r..w - r];
            interior.fill(0.0);
            for (j, kj) in k.iter().enumerate() {
                for (o, v) in interior.iter_mut().zip(&row[j..j + w - 2 * r]) {
                    *o += kj * v;
                }
            }
        }
    }
}

fn blur_columns(src: &[f32], dst: &mut [f32], w: usize, h: usize, k: &[f32]) {
    let r = k.len() / 2;
    for y in 0..h {
        let out = &mut dst[y * w..(y + 1) * w];
        out.fill(0.0);
        for (j, kj) in k.iter().enumerate() {
            let sy = reflect101(y as isize + j as isize - r as isize, h);
            let row = &src[sy * w..(sy + 1) * w];
            // whole rows at a time: a straight multiply-add over contiguous memory
            for (o, v) in out.iter_mut().zip(row) {
                *o += kj * v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::capture_to_preprocess::{Polarity, TriggerEdge};

    #[test]
    fn accumulates_signed_counts_in_the_window_only() {
        let mut image = EventImage::new(8, 4);
        let events = [
            PackedEvent::cd(0, 1, 1, Polarity::On),
            PackedEvent::cd(5, 1, 1, Polarity::On),
            PackedEvent::cd(6, 1, 1, Polarity::Off),
            PackedEvent::cd(7, 2, 3, Polarity::Off),
            PackedEvent::trigger(8, 0, TriggerEdge::Rising), // not a pixel
            PackedEvent::cd(50, 3, 3, Polarity::On),         // after the window
        ];
        image.accumulate(100, &events, 100, 140);
        image.finish();
        assert_eq!(image.signed[8 + 1], 1.0);
        assert_eq!(image.count(8 + 1), 3);
        assert_eq!(image.signed[3 * 8 + 2], -1.0);
        assert_eq!(image.signed[3 * 8 + 3], 0.0);
        assert_eq!(image.events, 4);
    }

    #[test]
    fn counts_saturate_per_polarity_without_spilling() {
        let mut image = EventImage::new(2, 1);
        let on: Vec<PackedEvent> = (0..300)
            .map(|t| PackedEvent::cd(t, 1, 0, Polarity::On))
            .collect();
        image.accumulate(0, &on, 0, 1000);
        image.accumulate(0, &[PackedEvent::cd(0, 1, 0, Polarity::Off)], 0, 1000);
        image.finish();
        assert_eq!(image.on_off[1], (255 << 8) | 1);
        assert_eq!(image.signed[1], 254.0);
        assert_eq!(image.signed[0], 0.0);
    }

    #[test]
    fn kernels_sum_to_one() {
        for k in [3, 5, 7, 9, 11] {
            let s: f32 = gaussian_kernel(k).iter().sum();
            assert!((s - 1.0).abs() < 1e-6, "{k}: {s}");
        }
    }
}
