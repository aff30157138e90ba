//! A fixed-capacity UTF-8 string that can live in shared memory.
//!
//! Owns: the byte layout (length + inline bytes). Never: allocates, or stores invalid UTF-8
//! (writes truncate on a character boundary).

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

    /// Replaces the content with `text`, truncated to the capacity on a character boundary.
    pub fn set(&mut self, text: &str) {
        let mut end = text.len().min(N);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
        self.len = end as u32;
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
}
