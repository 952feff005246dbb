//! [`SharedBytes`]: a byte range of a shared buffer, so that image data and semantic
//! maps pass from a message through the pipeline's stages without being copied.

use std::sync::Arc;

/// A byte range of a shared buffer (a message's bytes, or bytes of their own).
#[derive(Clone)]
pub struct SharedBytes {
    buf: Arc<[u8]>,
    start: usize,
    end: usize,
}

impl SharedBytes {
    /// The range of `buf` that `part` (a subslice of it) covers.
    pub(crate) fn of(buf: &Arc<[u8]>, part: &[u8]) -> Self {
        // `part` always lies inside `buf`; the clamps only keep a broken caller from
        // turning into an out-of-bounds slice later.
        let start = (part.as_ptr() as usize)
            .saturating_sub(buf.as_ptr() as usize)
            .min(buf.len());
        Self {
            buf: buf.clone(),
            start,
            end: (start + part.len()).min(buf.len()),
        }
    }

    /// Bytes not backed by a message.
    pub fn from_vec(v: Vec<u8>) -> Self {
        let end = v.len();
        Self {
            buf: Arc::from(v),
            start: 0,
            end,
        }
    }

    /// The first `n` bytes (all of them if there are fewer), sharing the buffer.
    pub fn prefix(&self, n: usize) -> Self {
        Self {
            buf: self.buf.clone(),
            start: self.start,
            end: self.start + n.min(self.end - self.start),
        }
    }

    /// The bytes, to change: in place when nothing else shares them, else copied first.
    pub fn make_mut(&mut self) -> &mut [u8] {
        let whole = self.start == 0 && self.end == self.buf.len();
        if !whole || Arc::get_mut(&mut self.buf).is_none() {
            *self = Self::from_vec(self.to_vec());
        }
        let (start, end) = (self.start, self.end);
        match Arc::get_mut(&mut self.buf) {
            Some(buf) => &mut buf[start..end],
            // Just made unique above.
            None => &mut [],
        }
    }
}

impl std::ops::Deref for SharedBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        &self.buf[self.start..self.end]
    }
}

impl PartialEq for SharedBytes {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl Eq for SharedBytes {}

impl std::fmt::Debug for SharedBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "<{} bytes>", self.end - self.start)
    }
}

impl Default for SharedBytes {
    fn default() -> Self {
        Self::from_vec(Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_share_and_copy_on_write() {
        let buf: Arc<[u8]> = Arc::from(vec![1u8, 2, 3, 4, 5]);
        let part = SharedBytes::of(&buf, &buf[1..4]);
        assert_eq!(&*part, &[2, 3, 4]);
        assert_eq!(
            part,
            SharedBytes::from_vec(vec![2, 3, 4]),
            "equal by contents"
        );
        assert_eq!(&*part.prefix(2), &[2, 3]);
        assert_eq!(&*part.prefix(9), &[2, 3, 4]);
        let mut changed = part.clone();
        changed.make_mut()[0] = 9;
        assert_eq!(&*changed, &[9, 3, 4]);
        assert_eq!(&*part, &[2, 3, 4], "the shared bytes are untouched");
        assert_eq!(&buf[..], &[1, 2, 3, 4, 5]);
        let mut own = SharedBytes::from_vec(vec![7, 8]);
        own.make_mut()[1] = 0;
        assert_eq!(&*own, &[7, 0]);
    }
}
