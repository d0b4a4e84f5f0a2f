//! The scalar trait shared by the f32 and f64 paths, and the few small fixed-size vector and
//! matrix helpers the kernels need (generic over the scalar, which glam is not).

use std::fmt::{Debug, Display};
use std::iter::Sum;
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub, SubAssign};

/// A floating-point scalar the simulation can run in: `f32` or `f64`.
///
/// Every numerical routine of the crate is written once against this trait, so the two
/// precisions run exactly the same algorithm.
pub trait Real:
    Copy
    + Send
    + Sync
    + Debug
    + Display
    + Default
    + PartialOrd
    + PartialEq
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Sum<Self>
{
    /// Zero.
    const ZERO: Self;
    /// One.
    const ONE: Self;
    /// Machine epsilon (unit roundoff times two).
    const EPSILON: Self;
    /// Smallest positive normal value.
    const MIN_POSITIVE: Self;
    /// `"f32"` or `"f64"`, for reports.
    const NAME: &'static str;
    /// Converts from `f64` (rounding to nearest for `f32`).
    fn from_f64(v: f64) -> Self;
    /// Converts to `f64` (exact).
    fn to_f64(self) -> f64;
    /// Square root.
    fn sqrt(self) -> Self;
    /// Absolute value.
    fn abs(self) -> Self;
    /// Neither NaN nor infinite.
    fn is_finite(self) -> bool;
    /// The larger of two values.
    fn max(self, other: Self) -> Self;
    /// The smaller of two values.
    fn min(self, other: Self) -> Self;
}

macro_rules! impl_real {
    ($t:ty, $name:literal) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const EPSILON: Self = <$t>::EPSILON;
            const MIN_POSITIVE: Self = <$t>::MIN_POSITIVE;
            const NAME: &'static str = $name;
            #[inline(always)]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline(always)]
            fn max(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn min(self, other: Self) -> Self {
                <$t>::min(self, other)
            }
        }
    };
}
impl_real!(f32, "f32");
impl_real!(f64, "f64");

/// A 3-vector of scalars.
pub type Vec3<T> = [T; 3];
/// A row-major 3x3 matrix: `m[row][col]`.
pub type Mat3<T> = [[T; 3]; 3];

/// The zero vector.
#[inline(always)]
pub fn zero3<T: Real>() -> Vec3<T> {
    [T::ZERO; 3]
}

/// `a + b`.
#[inline(always)]
pub fn add<T: Real>(a: Vec3<T>, b: Vec3<T>) -> Vec3<T> {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a - b`.
#[inline(always)]
pub fn sub<T: Real>(a: Vec3<T>, b: Vec3<T>) -> Vec3<T> {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `s * a`.
#[inline(always)]
pub fn scale<T: Real>(a: Vec3<T>, s: T) -> Vec3<T> {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a . b`.
#[inline(always)]
pub fn dot<T: Real>(a: Vec3<T>, b: Vec3<T>) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Euclidean length.
#[inline(always)]
pub fn norm<T: Real>(a: Vec3<T>) -> T {
    dot(a, a).sqrt()
}

/// The zero matrix.
#[inline(always)]
pub fn zero33<T: Real>() -> Mat3<T> {
    [[T::ZERO; 3]; 3]
}

/// The identity matrix.
#[inline(always)]
pub fn identity<T: Real>() -> Mat3<T> {
    let mut m = zero33();
    m[0][0] = T::ONE;
    m[1][1] = T::ONE;
    m[2][2] = T::ONE;
    m
}

/// `m v`.
#[inline(always)]
pub fn mat_vec<T: Real>(m: &Mat3<T>, v: Vec3<T>) -> Vec3<T> {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// `m^T v`.
#[inline(always)]
pub fn mat_t_vec<T: Real>(m: &Mat3<T>, v: Vec3<T>) -> Vec3<T> {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// `a b`.
#[inline(always)]
pub fn mat_mul<T: Real>(a: &Mat3<T>, b: &Mat3<T>) -> Mat3<T> {
    let mut c = zero33();
    for (i, row) in c.iter_mut().enumerate() {
        for (j, cij) in row.iter_mut().enumerate() {
            *cij = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}

/// `a^T b`.
#[inline(always)]
pub fn mat_t_mul<T: Real>(a: &Mat3<T>, b: &Mat3<T>) -> Mat3<T> {
    let mut c = zero33();
    for (i, row) in c.iter_mut().enumerate() {
        for (j, cij) in row.iter_mut().enumerate() {
            *cij = a[0][i] * b[0][j] + a[1][i] * b[1][j] + a[2][i] * b[2][j];
        }
    }
    c
}

/// Transpose.
#[inline(always)]
pub fn transpose<T: Real>(m: &Mat3<T>) -> Mat3<T> {
    [[m[0][0], m[1][0], m[2][0]], [m[0][1], m[1][1], m[2][1]], [m[0][2], m[1][2], m[2][2]]]
}

/// Determinant.
#[inline(always)]
pub fn det<T: Real>(m: &Mat3<T>) -> T {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// Frobenius norm.
#[inline(always)]
pub fn frobenius<T: Real>(m: &Mat3<T>) -> T {
    let mut s = T::ZERO;
    for row in m {
        s += dot(*row, *row);
    }
    s.sqrt()
}

/// Converts a vector between precisions.
#[inline(always)]
pub fn cast3<A: Real, B: Real>(v: Vec3<A>) -> Vec3<B> {
    [B::from_f64(v[0].to_f64()), B::from_f64(v[1].to_f64()), B::from_f64(v[2].to_f64())]
}

/// Converts a matrix between precisions.
#[inline(always)]
pub fn cast33<A: Real, B: Real>(m: &Mat3<A>) -> Mat3<B> {
    [cast3(m[0]), cast3(m[1]), cast3(m[2])]
}

/// The rotation `R` of the polar decomposition `F = R S` (S symmetric positive definite), by
/// Higham's scaled Newton iteration, in f64.
///
/// Returns `None` when `F` is singular or inverted (`det F <= 1e-9`): the polar rotation is not
/// defined by a proper rotation there and the caller keeps its previous rotation.
pub fn polar_rotation(f: &Mat3<f64>) -> Option<Mat3<f64>> {
    if !f.iter().flatten().all(|v| v.is_finite()) {
        return None;
    }
    let d = det(f);
    if d <= 1e-9 {
        return None;
    }
    let mut x = *f;
    for _ in 0..30 {
        let dx = det(&x);
        if dx.abs() < 1e-300 {
            return None;
        }
        // x^{-T} = cofactor(x) / det(x)
        let cof = [
            [
                x[1][1] * x[2][2] - x[1][2] * x[2][1],
                x[1][2] * x[2][0] - x[1][0] * x[2][2],
                x[1][0] * x[2][1] - x[1][1] * x[2][0],
            ],
            [
                x[0][2] * x[2][1] - x[0][1] * x[2][2],
                x[0][0] * x[2][2] - x[0][2] * x[2][0],
                x[0][1] * x[2][0] - x[0][0] * x[2][1],
            ],
            [
                x[0][1] * x[1][2] - x[0][2] * x[1][1],
                x[0][2] * x[1][0] - x[0][0] * x[1][2],
                x[0][0] * x[1][1] - x[0][1] * x[1][0],
            ],
        ];
        let mut inv_t = cof;
        for row in inv_t.iter_mut() {
            for v in row.iter_mut() {
                *v /= dx;
            }
        }
        let gamma = (frobenius(&inv_t) / frobenius(&x)).sqrt();
        let mut next = zero33();
        let mut change = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                next[i][j] = 0.5 * (gamma * x[i][j] + inv_t[i][j] / gamma);
                change += (next[i][j] - x[i][j]).powi(2);
            }
        }
        x = next;
        if change < 1e-28 {
            break;
        }
    }
    Some(x)
}

/// Disjoint sets over `0..n` in flat arrays: union by size, path halving.
#[derive(Debug, Clone)]
pub(crate) struct UnionFind {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl UnionFind {
    /// `n` singletons.
    pub(crate) fn new(n: usize) -> Self {
        Self { parent: (0..n as u32).collect(), size: vec![1; n] }
    }

    /// The representative of `i`'s set.
    pub(crate) fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let gp = self.parent[self.parent[i as usize] as usize];
            self.parent[i as usize] = gp;
            i = gp;
        }
        i
    }

    /// Joins the sets of `a` and `b` (the smaller under the larger; on a tie under `a`'s) and
    /// returns the joint set's representative.
    pub(crate) fn union(&mut self, a: u32, b: u32) -> u32 {
        let (a, b) = (self.find(a), self.find(b));
        if a == b {
            return a;
        }
        let (big, small) = if self.size[a as usize] >= self.size[b as usize] { (a, b) } else { (b, a) };
        self.parent[small as usize] = big;
        self.size[big as usize] += self.size[small as usize];
        big
    }

    /// The size of the set whose representative is `root`.
    pub(crate) fn size(&self, root: u32) -> u32 {
        self.size[root as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The polar rotation of `R S` is `R` to round-off, for a rotation and a stretch.
    #[test]
    fn polar_recovers_rotation() {
        let (s, c) = (0.7f64.sin(), 0.7f64.cos());
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let st = [[1.3, 0.2, 0.0], [0.2, 0.8, 0.1], [0.0, 0.1, 1.1]];
        let f = mat_mul(&r, &st);
        let got = polar_rotation(&f).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                assert!((got[i][j] - r[i][j]).abs() < 1e-12);
            }
        }
        let inverted = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(polar_rotation(&inverted).is_none());
    }
}
