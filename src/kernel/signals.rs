//! A signal matrix: equal-length channels in one contiguous allocation,
//! channel-major (channel `i` is `data[i * len..(i + 1) * len]`). It is the
//! form in which runs go through the compute backends and come back, so a
//! caller lends its inputs instead of copying them into nested vectors.
//!
//! A channel is a plain slice, which is what the kernels (`Poly::simulate`,
//! the lagged Gram, the SISO filters) read; faer's strided `MatRef` would
//! add stride handling to every one of them for nothing, as no caller needs a
//! sub-window without copying anyway.
//!
//! Layer: kernels (the bottom). Imports nothing from the crate.

/// Why a signal matrix cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SignalsError {
    #[error("channel {channel} has {got} samples, channel 0 has {want}")]
    Ragged { channel: usize, got: usize, want: usize },
    #[error("{channels} channels of {len} samples do not fit in memory")]
    TooLarge { channels: usize, len: usize },
}

/// `channels` signals of `len` samples each, channel-major in one vector.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Signals {
    data: Vec<f64>,
    channels: usize,
    len: usize,
}

/// `channels * len`, refused when it overflows `usize` or exceeds what one
/// allocation may hold (`isize::MAX` bytes).
fn checked_size(channels: usize, len: usize) -> Result<usize, SignalsError> {
    channels
        .checked_mul(len)
        .filter(|n| {
            n.checked_mul(std::mem::size_of::<f64>())
                .is_some_and(|b| b <= isize::MAX as usize)
        })
        .ok_or(SignalsError::TooLarge { channels, len })
}

impl Signals {
    /// `channels` channels of `len` zeros; the size is checked before
    /// anything is allocated.
    pub fn zeros(channels: usize, len: usize) -> Result<Signals, SignalsError> {
        let n = checked_size(channels, len)?;
        Ok(Signals {
            data: vec![0.0; n],
            channels,
            len,
        })
    }

    /// The channels `v` yields (`v[channel][t]`) packed into one allocation,
    /// each copied in and dropped before the next is taken, so that packing
    /// channels as they are made holds one of them apart at a time. Every
    /// channel must be as long as the first.
    pub fn from_channels<I: IntoIterator<Item = Vec<f64>>>(v: I) -> Result<Signals, SignalsError> {
        let mut v = v.into_iter();
        let Some(first) = v.next() else {
            return Ok(Signals::default());
        };
        let len = first.len();
        let expected = 1 + v.size_hint().0;
        let mut data = Vec::with_capacity(checked_size(expected, len)?);
        data.extend_from_slice(&first);
        drop(first);
        let mut channels = 1;
        for c in v {
            if c.len() != len {
                return Err(SignalsError::Ragged {
                    channel: channels,
                    got: c.len(),
                    want: len,
                });
            }
            checked_size(channels + 1, len)?;
            data.extend_from_slice(&c);
            channels += 1;
        }
        Ok(Signals { data, channels, len })
    }

    /// Number of channels.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Samples per channel.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the channels hold no samples (or there are none).
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Channel `i`; panics when `i` is not below [`Signals::channels`].
    pub fn channel(&self, i: usize) -> &[f64] {
        assert!(i < self.channels, "channel {i} of {}", self.channels);
        &self.data[i * self.len..(i + 1) * self.len]
    }

    /// Channel `i`, writable; panics when `i` is not below [`Signals::channels`].
    pub fn channel_mut(&mut self, i: usize) -> &mut [f64] {
        assert!(i < self.channels, "channel {i} of {}", self.channels);
        &mut self.data[i * self.len..(i + 1) * self.len]
    }

    /// The channels in order.
    pub fn iter(&self) -> Channels<'_> {
        Channels { s: self, next: 0 }
    }

    /// The channels in order, writable.
    pub fn iter_mut(&mut self) -> impl ExactSizeIterator<Item = &mut [f64]> + '_ {
        // `chunks_exact_mut(0)` panics, and zero-length channels have no data to split.
        let len = self.len.max(1);
        let empty = self.len == 0;
        let mut it = self.data.chunks_exact_mut(len);
        (0..self.channels).map(move |_| {
            if empty {
                Default::default()
            } else {
                it.next().expect("one chunk per channel")
            }
        })
    }

    /// The channels as slices, the form the kernels take (`u[channel][t]`).
    pub fn slices(&self) -> Vec<&[f64]> {
        self.iter().collect()
    }

    /// The channels as separate vectors, for callers that keep them apart.
    pub fn into_channels(self) -> Vec<Vec<f64>> {
        self.iter().map(|c| c.to_vec()).collect()
    }

    /// Every channel reversed in time.
    pub fn reversed(&self) -> Signals {
        let mut r = self.clone();
        r.iter_mut().for_each(|c| c.reverse());
        r
    }
}

/// The channels of a [`Signals`], in order.
#[derive(Debug, Clone)]
pub struct Channels<'a> {
    s: &'a Signals,
    next: usize,
}

impl<'a> Iterator for Channels<'a> {
    type Item = &'a [f64];
    fn next(&mut self) -> Option<&'a [f64]> {
        let i = self.next;
        (i < self.s.channels).then(|| {
            self.next += 1;
            self.s.channel(i)
        })
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.s.channels - self.next;
        (left, Some(left))
    }
}

impl ExactSizeIterator for Channels<'_> {}

impl<'a> IntoIterator for &'a Signals {
    type Item = &'a [f64];
    type IntoIter = Channels<'a>;
    fn into_iter(self) -> Channels<'a> {
        self.iter()
    }
}

/// `s[i]` is channel `i`, as with nested vectors.
impl std::ops::Index<usize> for Signals {
    type Output = [f64];
    fn index(&self, i: usize) -> &[f64] {
        self.channel(i)
    }
}

impl std::ops::IndexMut<usize> for Signals {
    fn index_mut(&mut self, i: usize) -> &mut [f64] {
        self.channel_mut(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_are_contiguous_rows_of_the_packed_data() {
        let s = Signals::from_channels(vec![vec![1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0]]).unwrap();
        assert_eq!((s.channels(), s.len()), (2, 3));
        assert_eq!(s.channel(1), &[4.0, 5.0, 6.0]);
        assert_eq!(s.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(s.slices(), vec![&[1.0, 2.0, 3.0][..], &[4.0, 5.0, 6.0][..]]);
        assert_eq!(
            s.reversed().into_channels(),
            vec![vec![3.0, 2.0, 1.0], vec![6.0, 5.0, 4.0]]
        );
        let mut z = Signals::zeros(3, 2).unwrap();
        z.channel_mut(2)[1] = 7.0;
        assert_eq!(z[2], [0.0, 7.0]);
        z.iter_mut().for_each(|c| c[0] = 1.0);
        assert_eq!(z.into_channels(), vec![vec![1.0, 0.0], vec![1.0, 0.0], vec![1.0, 7.0]]);
    }

    #[test]
    fn empty_channels_and_no_channels() {
        let s = Signals::zeros(4, 0).unwrap();
        assert_eq!(s.iter().count(), 4);
        assert!(s.is_empty() && s.channel(3).is_empty());
        let mut s = s;
        assert_eq!(s.iter_mut().count(), 4);
        let none = Signals::from_channels(Vec::new()).unwrap();
        assert_eq!((none.channels(), none.len()), (0, 0));
    }

    #[test]
    fn ragged_and_oversized_matrices_are_refused_before_allocating() {
        let e = Signals::from_channels(vec![vec![0.0; 3], vec![0.0; 3], vec![0.0; 2]]).unwrap_err();
        assert_eq!(
            e,
            SignalsError::Ragged {
                channel: 2,
                got: 2,
                want: 3
            }
        );
        assert_eq!(
            Signals::zeros(usize::MAX / 2, 3).unwrap_err(),
            SignalsError::TooLarge {
                channels: usize::MAX / 2,
                len: 3
            }
        );
        assert!(Signals::zeros(1 << 20, 1 << 40).is_err());
    }
}
