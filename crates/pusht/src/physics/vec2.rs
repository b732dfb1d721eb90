//! Chipmunk's 2-D vector and transform helpers (`cpVect.h`, `cpTransform.h`, `chipmunk_types.h`).
//!
//! Every function spells out the exact floating-point expression Chipmunk 7.0.3 evaluates, in the
//! same operand order, so that our f64 results round like pymunk's. Do not "simplify" them.

/// A 2-D vector (`cpVect`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct V {
    pub x: f64,
    pub y: f64,
}

/// Shorthand constructor.
#[inline]
pub const fn v(x: f64, y: f64) -> V {
    V { x, y }
}

/// `CPFLOAT_MIN` (`DBL_MIN`).
pub const CPFLOAT_MIN: f64 = f64::MIN_POSITIVE;

// Named after cpvadd/cpvsub/cpvneg on purpose: each call is one Chipmunk expression.
#[allow(clippy::should_implement_trait)]
impl V {
    pub const ZERO: V = v(0.0, 0.0);
    #[inline]
    pub fn add(self, o: V) -> V {
        v(self.x + o.x, self.y + o.y)
    }
    #[inline]
    pub fn sub(self, o: V) -> V {
        v(self.x - o.x, self.y - o.y)
    }
    #[inline]
    pub fn neg(self) -> V {
        v(-self.x, -self.y)
    }
    #[inline]
    pub fn mult(self, s: f64) -> V {
        v(self.x * s, self.y * s)
    }
    #[inline]
    pub fn dot(self, o: V) -> f64 {
        self.x * o.x + self.y * o.y
    }
    /// `cpvcross`: the z component of the 3-D cross product.
    #[inline]
    pub fn cross(self, o: V) -> f64 {
        self.x * o.y - self.y * o.x
    }
    /// `cpvperp`: rotated +90°.
    #[inline]
    pub fn perp(self) -> V {
        v(-self.y, self.x)
    }
    /// `cpvrperp`: rotated −90°.
    #[inline]
    pub fn rperp(self) -> V {
        v(self.y, -self.x)
    }
    #[inline]
    pub fn lengthsq(self) -> f64 {
        self.dot(self)
    }
    #[inline]
    pub fn length(self) -> f64 {
        self.dot(self).sqrt()
    }
    /// `cpvnormalize`: `v * 1/(|v| + DBL_MIN)` (never divides by zero).
    #[inline]
    pub fn normalize(self) -> V {
        self.mult(1.0 / (self.length() + CPFLOAT_MIN))
    }
    /// `cpvrotate`: complex multiplication.
    #[inline]
    pub fn rotate(self, o: V) -> V {
        v(self.x * o.x - self.y * o.y, self.x * o.y + self.y * o.x)
    }
    /// `cpvlerp(a, b, t) = a(1−t) + bt`.
    #[inline]
    pub fn lerp(self, o: V, t: f64) -> V {
        self.mult(1.0 - t).add(o.mult(t))
    }
}

/// `cpfmax` (`a > b ? a : b`).
#[inline]
pub fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}
/// `cpfmin` (`a < b ? a : b`).
#[inline]
pub fn fmin(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}
/// `cpfclamp(f, lo, hi) = min(max(f, lo), hi)`.
#[inline]
pub fn fclamp(f: f64, lo: f64, hi: f64) -> f64 {
    fmin(fmax(f, lo), hi)
}
/// `cpfclamp01(f) = max(0, min(f, 1))`.
#[inline]
pub fn fclamp01(f: f64) -> f64 {
    fmax(0.0, fmin(f, 1.0))
}

/// An affine transform `[a c tx; b d ty]` (`cpTransform`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub d: f64,
    pub tx: f64,
    pub ty: f64,
}

impl Transform {
    pub const IDENTITY: Transform = Transform { a: 1.0, b: 0.0, c: 0.0, d: 1.0, tx: 0.0, ty: 0.0 };
    /// `cpTransformPoint`.
    #[inline]
    pub fn point(&self, p: V) -> V {
        v(self.a * p.x + self.c * p.y + self.tx, self.b * p.x + self.d * p.y + self.ty)
    }
    /// `cpTransformVect`.
    #[inline]
    pub fn vect(&self, p: V) -> V {
        v(self.a * p.x + self.c * p.y, self.b * p.x + self.d * p.y)
    }
}

/// Chipmunk's bounding box (`cpBB`: left, bottom, right, top).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BB {
    pub l: f64,
    pub b: f64,
    pub r: f64,
    pub t: f64,
}

impl BB {
    /// `cpBBIntersects`.
    #[inline]
    pub fn intersects(&self, o: &BB) -> bool {
        self.l <= o.r && o.l <= self.r && self.b <= o.t && o.b <= self.t
    }
    /// `cpBBCenter`: `cpvlerp((l,b), (r,t), 0.5)`.
    #[inline]
    pub fn center(&self) -> V {
        v(self.l, self.b).lerp(v(self.r, self.t), 0.5)
    }
}
