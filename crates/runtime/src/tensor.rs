//! [`Seq`]: the activations of the 1-D networks, a batch of channel × time sequences.
//!
//! Stored channel-major, `data[(c·B + b)·T + t]`, so that a convolution over the whole batch is
//! one matrix product: the weights (C_out × C_in·k) times the unfolded input (C_in·k × B·T) gives
//! the output already in this layout.

/// A (C, B, T) block of f32 activations, channel-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Seq {
    pub c: usize,
    pub b: usize,
    pub t: usize,
    pub data: Vec<f32>,
}

impl Seq {
    /// Zeros of the given shape.
    pub fn zeros(c: usize, b: usize, t: usize) -> Self {
        Self { c, b, t, data: vec![0.0; c * b * t] }
    }

    /// From PyTorch's (B, T, C) layout (the action sequences' layout), row-major.
    pub fn from_btc(x: &[f32], b: usize, t: usize, c: usize) -> Self {
        let mut s = Self::zeros(c, b, t);
        for bi in 0..b {
            for ti in 0..t {
                for ci in 0..c {
                    s.data[(ci * b + bi) * t + ti] = x[(bi * t + ti) * c + ci];
                }
            }
        }
        s
    }

    /// Back to (B, T, C), row-major.
    pub fn to_btc(&self) -> Vec<f32> {
        let (b, t, c) = (self.b, self.t, self.c);
        let mut out = vec![0.0; b * t * c];
        for ci in 0..c {
            for bi in 0..b {
                for ti in 0..t {
                    out[(bi * t + ti) * c + ci] = self.data[(ci * b + bi) * t + ti];
                }
            }
        }
        out
    }

    /// The T values of channel c in batch item b.
    pub fn row(&self, c: usize, b: usize) -> &[f32] {
        let i = (c * self.b + b) * self.t;
        &self.data[i..i + self.t]
    }

    /// Channel-wise concatenation [self ‖ other] (same B and T).
    pub fn cat_channels(&self, other: &Seq) -> Seq {
        debug_assert_eq!((self.b, self.t), (other.b, other.t));
        let mut data = Vec::with_capacity(self.data.len() + other.data.len());
        data.extend_from_slice(&self.data);
        data.extend_from_slice(&other.data);
        Seq { c: self.c + other.c, b: self.b, t: self.t, data }
    }

    /// self += other, elementwise (same shape).
    pub fn add_assign(&mut self, other: &Seq) {
        debug_assert_eq!(self.data.len(), other.data.len());
        self.data.iter_mut().zip(&other.data).for_each(|(a, b)| *a += b);
    }
}
