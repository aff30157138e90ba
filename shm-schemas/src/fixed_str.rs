//! A fixed-capacity UTF-8 string that can live in shared memory.
//!
//! Owns: the byte layout (length + inline bytes). Never: allocates, or stores invalid UTF-8
//! (writes truncate on a character boundary; a sentence that does not fit ends at a word with
//! `…`, so a reader never sees "at least 12 are ne").

use iceoryx2::prelude::ZeroCopySend;

/// A string of at most `N` bytes stored inline, for names and error texts in messages.
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct FixedStr<const N: usize> {
    len: u32,
    bytes: [u8; N],
}

impl<const N: usize> FixedStr<N> {
    /// An empty string.
    pub const fn empty() -> Self {
        Self {
            len: 0,
            bytes: [0; N],
        }
    }

    /// Copies `text`, truncated to the capacity on a character boundary.
    pub fn new(text: &str) -> Self {
        let mut out = Self::empty();
        out.set(text);
        out
    }

    /// Replaces the content with `text`, truncated to the capacity on a character boundary;
    /// text with spaces that does not fit is cut after its last whole word and ends in `…`.
    pub fn set(&mut self, text: &str) {
        let boundary = |mut end: usize| {
            while !text.is_char_boundary(end) {
                end -= 1;
            }
            end
        };
        const ELLIPSIS: &str = "…";
        let (end, ellipsis) = if text.len() <= N {
            (text.len(), false)
        } else if N > ELLIPSIS.len() + 8 {
            // Room for the ellipsis; the cut goes back to the last space, unless that would
            // lose more than half the room (one long word: cut inside it).
            let room = boundary(N - ELLIPSIS.len());
            let word = text[..room].rfind(' ').filter(|&s| s >= room / 2);
            (word.unwrap_or(room), true)
        } else {
            (boundary(N), false)
        };
        let cut = text[..end].trim_end();
        self.bytes[..cut.len()].copy_from_slice(cut.as_bytes());
        let mut len = cut.len();
        if ellipsis {
            self.bytes[len..len + ELLIPSIS.len()].copy_from_slice(ELLIPSIS.as_bytes());
            len += ELLIPSIS.len();
        }
        self.len = len as u32;
    }

    /// The text. A corrupt length (only possible through foreign writers) reads as empty.
    pub fn as_str(&self) -> &str {
        let len = (self.len as usize).min(N);
        std::str::from_utf8(&self.bytes[..len]).unwrap_or("")
    }

    /// True when no text is stored.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl<const N: usize> Default for FixedStr<N> {
    fn default() -> Self {
        Self::empty()
    }
}

impl<const N: usize> std::fmt::Debug for FixedStr<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl<const N: usize> std::fmt::Display for FixedStr<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncates_on_char_boundary() {
        let s = FixedStr::<4>::new("aé€");
        assert_eq!(s.as_str(), "aé");
        let s = FixedStr::<8>::new("capture");
        assert_eq!(s.as_str(), "capture");
        assert!(FixedStr::<8>::empty().is_empty());
    }

    #[test]
    fn a_sentence_that_does_not_fit_ends_at_a_word() {
        let text = "from static map only (dynamic map: 0 correspondences, at least 12 are needed)";
        let s = FixedStr::<64>::new(text);
        assert_eq!(
            s.as_str(),
            "from static map only (dynamic map: 0 correspondences, at…"
        );
        assert!(s.as_str().len() <= 64);
        // One long word is cut inside it, still with the mark.
        let s = FixedStr::<16>::new("/a/very/long/path/without/spaces");
        assert_eq!(s.as_str(), "/a/very/long/…");
        assert!(s.as_str().len() <= 16);
        // Every length keeps within the capacity and valid UTF-8.
        for n in 0..text.len() {
            let t = &text[..n];
            assert!(FixedStr::<20>::new(t).as_str().len() <= 20);
        }
        assert_eq!(
            FixedStr::<20>::new("exactly twenty bytes").as_str(),
            "exactly twenty bytes"
        );
    }
}
