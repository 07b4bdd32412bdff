//! The ray–triangle test: Möller–Trumbore with a small barycentric tolerance — the scalar
//! reference, one ray against a block of four triangles ([`Tri4`]), and four rays against one
//! triangle ([`Tri::hits4`], for packets), one SSE lane each; and the same on eight AVX lanes
//! ([`moller8`]: a leaf's two blocks, or a packet's [`Rays8`]).
//!
//! A "triangle" here is `v0 + u e1 + v e2` over `u, v >= 0` and either `u + v <= 1` (a
//! triangle) or `u, v <= 1` (a parallelogram: a quadrilateral patch whose corners are `v0`,
//! `v0 + e1`, `v0 + e1 + e2`, `v0 + e2`, tested as one primitive instead of two triangles, which
//! halves the leaves of grid-split radiosity scenes). The two differ only in the bound on `v`:
//! `v + w u <= 1` with `w` one or zero, so one test serves both.
//!
//! All forms perform the same IEEE operations in the same order — cross products as
//! `a.y b.z - a.z b.y`, dot products as `(x + y) + z`, one true division — so a lane's answer is
//! bit for bit the single-ray answer (tested in `tests::lanes_match_single_rays`).

use glam::{Vec3A, Vec4};

/// Barycentric tolerance of the triangle test: neighbouring triangles overlap by this much
/// instead of leaving cracks along shared edges.
pub const BARY_EPS: f32 = 1e-6;

/// A ray as the triangle test sees it: hits count for `tmin <= t < tmax`.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: Vec3A,
    pub direction: Vec3A,
    pub tmin: f32,
    pub tmax: f32,
}

/// A triangle or parallelogram with precomputed edges, its unit normal, and its patch.
#[derive(Clone, Copy, Debug)]
pub struct Tri {
    pub v0: Vec3A,
    pub e1: Vec3A,
    pub e2: Vec3A,
    /// Weight of `u` in the bound `v + w u <= 1`: 1 for a triangle, 0 for a parallelogram.
    pub w: f32,
    /// `e1 x e2` normalised (in f64), zero when degenerate: for plane exclusion and
    /// [`Tri4::apart`].
    pub normal: Vec3A,
    pub patch: u32,
}

impl Tri {
    /// The triangle `a b c`.
    pub fn new(a: Vec3A, b: Vec3A, c: Vec3A, patch: u32) -> Tri {
        Tri::with_edges(a, b - a, c - a, 1.0, patch)
    }

    /// The parallelogram with corners `a`, `b`, `b + d - a`, `d`.
    pub fn parallelogram(a: Vec3A, b: Vec3A, d: Vec3A, patch: u32) -> Tri {
        Tri::with_edges(a, b - a, d - a, 0.0, patch)
    }

    fn with_edges(v0: Vec3A, e1: Vec3A, e2: Vec3A, w: f32, patch: u32) -> Tri {
        let normal = e1.as_dvec3().cross(e2.as_dvec3()).normalize_or_zero().as_vec3a();
        Tri { v0, e1, e2, w, normal, patch }
    }

    /// The corners spanned: three for a triangle, four for a parallelogram.
    pub fn corners(&self) -> impl Iterator<Item = Vec3A> + '_ {
        let far = (self.w == 0.0).then_some(self.v0 + self.e1 + self.e2);
        [self.v0, self.v0 + self.e1, self.v0 + self.e2].into_iter().chain(far)
    }

    /// The area spanned: `|e1 x e2|` for a parallelogram, half that for a triangle.
    pub fn area(&self) -> f32 {
        self.e1.cross(self.e2).length() * if self.w == 0.0 { 1.0 } else { 0.5 }
    }

    /// Möller–Trumbore: the distance `t` along `ray` with `tmin <= t < tmax`, or `INFINITY`.
    /// The reference that [`Tri4::intersect`] and [`Tri::hits4`] reproduce lane by lane (the
    /// traversals use those).
    #[cfg_attr(not(test), allow(dead_code))]
    #[inline(always)]
    pub fn intersect(&self, ray: &Ray) -> f32 {
        let p = cross(ray.direction, self.e2);
        let det = dot(self.e1, p);
        if det == 0.0 {
            return f32::INFINITY;
        }
        let inv = 1.0 / det;
        let s = ray.origin - self.v0;
        let u = dot(s, p) * inv;
        if !(u >= -BARY_EPS && u <= 1.0 + BARY_EPS) {
            return f32::INFINITY;
        }
        let q = cross(s, self.e1);
        let v = dot(ray.direction, q) * inv;
        if !(v >= -BARY_EPS && v + self.w * u <= 1.0 + BARY_EPS) {
            return f32::INFINITY;
        }
        let t = dot(self.e2, q) * inv;
        if t >= ray.tmin && t < ray.tmax {
            t
        } else {
            f32::INFINITY
        }
    }

    /// [`Tri::intersect`] for four rays at once: bit `i` of the result is set when lane `i` hits.
    #[inline(always)]
    pub fn hits4(&self, rays: &Rays4) -> u32 {
        let (_, hit) = moller4(
            rays.origin,
            rays.direction,
            [splat3(self.v0), splat3(self.e1), splat3(self.e2)],
            Vec4::splat(self.w),
            rays.tmin,
            rays.tmax,
        );
        hit.bitmask()
    }
}

/// Four triangles in structure-of-arrays form, one per SSE lane (a BVH leaf). Unused lanes are
/// degenerate (`det = 0`) and never hit. What a nearest-hit test reads comes first, in the first
/// three cache lines; the normals (read on a hit, and by packets) last.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(64))]
pub struct Tri4 {
    pub(super) v0: [Vec4; 3],
    pub(super) e1: [Vec4; 3],
    pub(super) e2: [Vec4; 3],
    /// [`Tri::w`] per lane.
    pub(super) w: Vec4,
    pub patch: [u32; 4],
    /// [`Tri::normal`] per lane.
    pub(super) normal: [Vec4; 3],
}

impl Tri4 {
    /// The triangles `tris` (at most four) in lanes `0..tris.len()`.
    pub fn new(tris: &[Tri]) -> Tri4 {
        assert!(tris.len() <= 4, "a Tri4 holds at most 4 triangles");
        let mut block = Tri4 {
            v0: [Vec4::ZERO; 3],
            e1: [Vec4::ZERO; 3],
            e2: [Vec4::ZERO; 3],
            w: Vec4::ONE,
            patch: [u32::MAX; 4],
            normal: [Vec4::ZERO; 3],
        };
        for (lane, tri) in tris.iter().enumerate() {
            for axis in 0..3 {
                block.v0[axis][lane] = tri.v0[axis];
                block.e1[axis][lane] = tri.e1[axis];
                block.e2[axis][lane] = tri.e2[axis];
                block.normal[axis][lane] = tri.normal[axis];
            }
            block.w[lane] = tri.w;
            block.patch[lane] = tri.patch;
        }
        block
    }

    /// [`Tri::intersect`] of one ray against the four triangles: `t` per lane, `INFINITY` for a
    /// miss.
    #[inline(always)]
    pub fn intersect(&self, ray: &Rays4) -> Vec4 {
        let (t, hit) = moller4(ray.origin, ray.direction, [self.v0, self.e1, self.e2], self.w, ray.tmin, ray.tmax);
        Vec4::select(hit, t, Vec4::INFINITY)
    }

    /// The triangle in `lane` (the same values [`Tri4::new`] was given).
    #[inline(always)]
    pub fn lane(&self, lane: usize) -> Tri {
        let pick = |v: &[Vec4; 3]| Vec3A::new(v[0][lane], v[1][lane], v[2][lane]);
        Tri {
            v0: pick(&self.v0),
            e1: pick(&self.e1),
            e2: pick(&self.e2),
            w: self.w[lane],
            normal: pick(&self.normal),
            patch: self.patch[lane],
        }
    }

    /// The lanes whose triangle's plane has `from` and the whole box `centre +- half` strictly on
    /// one side, farther than `margin`: no segment from `from` into the box can cross it.
    ///
    /// Conservative for the triangle test: a segment whose ends are both `margin` from the
    /// plane stays that far from it throughout, while Möller–Trumbore's hit point is off the
    /// plane only by rounding of the coordinates (about `scale * 2^-23`), so with `margin` far
    /// above that a skipped triangle would never have been reported hit.
    #[inline(always)]
    pub fn apart(&self, from: Vec3A, centre: Vec3A, half: Vec3A, margin: f32) -> u32 {
        let offset =
            |p: Vec3A| [Vec4::splat(p.x) - self.v0[0], Vec4::splat(p.y) - self.v0[1], Vec4::splat(p.z) - self.v0[2]];
        let at_from = dot4(self.normal, offset(from));
        let at_centre = dot4(self.normal, offset(centre));
        let reach = dot4([self.normal[0].abs(), self.normal[1].abs(), self.normal[2].abs()], splat3(half));
        let m = Vec4::splat(margin);
        let above = at_from.cmpgt(m) & (at_centre - reach).cmpgt(m);
        let below = at_from.cmplt(-m) & (at_centre + reach).cmplt(-m);
        (above | below).bitmask()
    }

    /// The lanes whose triangle lies in `plane` (within `eps`): `Accel::excluded` lane by lane,
    /// with the same operations.
    #[inline(always)]
    pub fn in_plane(&self, normal: [Vec4; 3], offset: Vec4, eps: Vec4) -> u32 {
        let parallel = dot4(self.normal, normal).abs().cmpgt(Vec4::splat(super::PARALLEL));
        let near = (dot4(normal, self.v0) - offset).abs().cmplt(eps);
        (parallel & near).bitmask()
    }
}

/// Four rays in structure-of-arrays form, one per SSE lane. Unused lanes have `tmax = -inf`.
#[derive(Clone, Copy, Debug)]
pub struct Rays4 {
    pub origin: [Vec4; 3],
    pub direction: [Vec4; 3],
    pub tmin: Vec4,
    pub tmax: Vec4,
}

impl Rays4 {
    pub const EMPTY: Rays4 =
        Rays4 { origin: [Vec4::ZERO; 3], direction: [Vec4::ONE; 3], tmin: Vec4::ZERO, tmax: Vec4::NEG_INFINITY };

    /// One ray in all four lanes (for [`Tri4::intersect`]).
    #[inline(always)]
    pub fn splat(ray: &Ray) -> Rays4 {
        Rays4 {
            origin: splat3(ray.origin),
            direction: splat3(ray.direction),
            tmin: Vec4::splat(ray.tmin),
            tmax: Vec4::splat(ray.tmax),
        }
    }

    pub fn set(&mut self, lane: usize, ray: &Ray) {
        for axis in 0..3 {
            self.origin[axis][lane] = ray.origin[axis];
            self.direction[axis][lane] = ray.direction[axis];
        }
        self.tmin[lane] = ray.tmin;
        self.tmax[lane] = ray.tmax;
    }
}

/// A group of a packet's rays tested together against one triangle ([`super::packet`]): four
/// in SSE lanes ([`Rays4`]) or eight in AVX lanes ([`Rays8`]). Lanes beyond the rays set
/// never hit.
pub trait RayGroup: Copy {
    /// Rays per group.
    const LANES: usize;
    /// Enough groups for a packet of [`super::packet::PACKET`] rays.
    type Packet: AsRef<[Self]> + AsMut<[Self]>;
    /// A packet's groups, every lane unused.
    fn packet() -> Self::Packet;
    fn set(&mut self, lane: usize, ray: &Ray);
    /// [`Tri::intersect`] lane by lane: bit `i` is set when lane `i` hits `tri`.
    fn hits(&self, tri: &Tri) -> u32;
}

impl RayGroup for Rays4 {
    const LANES: usize = 4;
    type Packet = [Rays4; super::packet::PACKET / 4];

    fn packet() -> Self::Packet {
        [Rays4::EMPTY; super::packet::PACKET / 4]
    }

    #[inline(always)]
    fn set(&mut self, lane: usize, ray: &Ray) {
        Rays4::set(self, lane, ray)
    }

    #[inline(always)]
    fn hits(&self, tri: &Tri) -> u32 {
        tri.hits4(self)
    }
}

/// Eight rays in structure-of-arrays form, one per AVX lane (`[axis][lane]`). Unused lanes
/// have `tmax = -inf`. Used only where the CPU has AVX2 (`Accel::build`).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
pub struct Rays8 {
    origin: [[f32; 8]; 3],
    direction: [[f32; 8]; 3],
    tmin: [f32; 8],
    tmax: [f32; 8],
}

#[cfg(target_arch = "x86_64")]
impl Rays8 {
    /// Every lane unused (as [`Rays4::EMPTY`]).
    pub const EMPTY: Rays8 =
        Rays8 { origin: [[0.0; 8]; 3], direction: [[1.0; 8]; 3], tmin: [0.0; 8], tmax: [f32::NEG_INFINITY; 8] };
}

#[cfg(target_arch = "x86_64")]
impl RayGroup for Rays8 {
    const LANES: usize = 8;
    type Packet = [Rays8; super::packet::PACKET / 8];

    fn packet() -> Self::Packet {
        [Rays8::EMPTY; super::packet::PACKET / 8]
    }

    #[inline(always)]
    fn set(&mut self, lane: usize, ray: &Ray) {
        for axis in 0..3 {
            self.origin[axis][lane] = ray.origin[axis];
            self.direction[axis][lane] = ray.direction[axis];
        }
        self.tmin[lane] = ray.tmin;
        self.tmax[lane] = ray.tmax;
    }

    #[inline(always)]
    fn hits(&self, tri: &Tri) -> u32 {
        use std::arch::x86_64::*;
        // SAFETY: only called inside functions compiled with AVX2 enabled, after detecting it
        // (`Accel::trace_packet_avx`); the rows are 32-byte aligned (`repr(align(32))`).
        unsafe {
            let load = |row: &[f32; 8]| _mm256_load_ps(row.as_ptr());
            let rows = |rows: &[[f32; 8]; 3]| [load(&rows[0]), load(&rows[1]), load(&rows[2])];
            let (_, hit) = moller8(
                rows(&self.origin),
                rows(&self.direction),
                [splat8(tri.v0), splat8(tri.e1), splat8(tri.e2)],
                _mm256_set1_ps(tri.w),
                load(&self.tmin),
                load(&self.tmax),
            );
            _mm256_movemask_ps(hit) as u32
        }
    }
}

/// Möller–Trumbore on four lanes, each lane exactly [`Tri::intersect`]'s operations: `t` and
/// the mask of lanes with a hit in `[tmin, tmax)`. `triangle` is `[v0, e1, e2]`, `w` the
/// weight of `u` in the bound on `v` ([`Tri::w`]).
#[inline(always)]
fn moller4(
    origin: [Vec4; 3],
    direction: [Vec4; 3],
    [v0, e1, e2]: [[Vec4; 3]; 3],
    w: Vec4,
    tmin: Vec4,
    tmax: Vec4,
) -> (Vec4, glam::BVec4A) {
    let [dx, dy, dz] = direction;
    // p = d x e2
    let p = [dy * e2[2] - dz * e2[1], dz * e2[0] - dx * e2[2], dx * e2[1] - dy * e2[0]];
    let det = dot4(e1, p);
    let inv = Vec4::ONE / det;
    let s = [origin[0] - v0[0], origin[1] - v0[1], origin[2] - v0[2]];
    let u = dot4(s, p) * inv;
    // q = s x e1
    let q = [s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]];
    let v = dot4(direction, q) * inv;
    let t = dot4(e2, q) * inv;
    let (lo, hi) = (Vec4::splat(-BARY_EPS), Vec4::splat(1.0 + BARY_EPS));
    let hit = det.cmpne(Vec4::ZERO)
        & u.cmpge(lo)
        & u.cmple(hi)
        & v.cmpge(lo)
        & (v + w * u).cmple(hi)
        & t.cmpge(tmin)
        & t.cmplt(tmax);
    (t, hit)
}

/// [`moller4`] on eight AVX lanes, the same IEEE operations in the same order (no fused
/// multiply-adds), so each lane's `t` and hit are bit for bit [`Tri::intersect`]'s: `t` and the
/// mask of lanes with a hit in `[tmin, tmax)`, all ones or all zeros per lane.
///
/// # Safety
/// The CPU must have AVX; call only from functions compiled with AVX enabled.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub unsafe fn moller8(
    origin: [std::arch::x86_64::__m256; 3],
    direction: [std::arch::x86_64::__m256; 3],
    [v0, e1, e2]: [[std::arch::x86_64::__m256; 3]; 3],
    w: std::arch::x86_64::__m256,
    tmin: std::arch::x86_64::__m256,
    tmax: std::arch::x86_64::__m256,
) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256) {
    use std::arch::x86_64::*;
    let (mul, sub, add, and) = (_mm256_mul_ps, _mm256_sub_ps, _mm256_add_ps, _mm256_and_ps);
    let dot = |x: [__m256; 3], y: [__m256; 3]| add(add(mul(x[0], y[0]), mul(x[1], y[1])), mul(x[2], y[2]));
    let [dx, dy, dz] = direction;
    let p =
        [sub(mul(dy, e2[2]), mul(dz, e2[1])), sub(mul(dz, e2[0]), mul(dx, e2[2])), sub(mul(dx, e2[1]), mul(dy, e2[0]))];
    let det = dot(e1, p);
    let inv = _mm256_div_ps(_mm256_set1_ps(1.0), det);
    let s = [sub(origin[0], v0[0]), sub(origin[1], v0[1]), sub(origin[2], v0[2])];
    let u = mul(dot(s, p), inv);
    let q = [
        sub(mul(s[1], e1[2]), mul(s[2], e1[1])),
        sub(mul(s[2], e1[0]), mul(s[0], e1[2])),
        sub(mul(s[0], e1[1]), mul(s[1], e1[0])),
    ];
    let v = mul(dot(direction, q), inv);
    let t = mul(dot(e2, q), inv);
    let (lo, hi) = (_mm256_set1_ps(-BARY_EPS), _mm256_set1_ps(1.0 + BARY_EPS));
    let hit = and(
        and(
            and(_mm256_cmp_ps::<_CMP_NEQ_UQ>(det, _mm256_setzero_ps()), _mm256_cmp_ps::<_CMP_GE_OQ>(u, lo)),
            and(_mm256_cmp_ps::<_CMP_LE_OQ>(u, hi), _mm256_cmp_ps::<_CMP_GE_OQ>(v, lo)),
        ),
        and(
            and(_mm256_cmp_ps::<_CMP_LE_OQ>(add(v, mul(w, u)), hi), _mm256_cmp_ps::<_CMP_GE_OQ>(t, tmin)),
            _mm256_cmp_ps::<_CMP_LT_OQ>(t, tmax),
        ),
    );
    (t, hit)
}

/// `(a.x b.x + a.y b.y) + a.z b.z`, spelled out so that every platform rounds alike.
#[inline(always)]
pub fn dot(a: Vec3A, b: Vec3A) -> f32 {
    a.x * b.x + a.y * b.y + a.z * b.z
}

/// `a x b` as `(a.y b.z - a.z b.y, a.z b.x - a.x b.z, a.x b.y - a.y b.x)`.
#[cfg_attr(not(test), allow(dead_code))]
#[inline(always)]
fn cross(a: Vec3A, b: Vec3A) -> Vec3A {
    Vec3A::new(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)
}

/// `v`'s coordinates, each in all four lanes.
#[inline(always)]
pub(super) fn splat3(v: Vec3A) -> [Vec4; 3] {
    [Vec4::splat(v.x), Vec4::splat(v.y), Vec4::splat(v.z)]
}

/// `v`'s coordinates, each in all eight AVX lanes.
///
/// # Safety
/// The CPU must have AVX; call only from functions compiled with AVX enabled.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn splat8(v: Vec3A) -> [std::arch::x86_64::__m256; 3] {
    use std::arch::x86_64::_mm256_set1_ps;
    [_mm256_set1_ps(v.x), _mm256_set1_ps(v.y), _mm256_set1_ps(v.z)]
}

/// [`dot`] lane by lane.
#[inline(always)]
fn dot4(a: [Vec4; 3], b: [Vec4; 3]) -> Vec4 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn unit(rng: &mut Xoshiro256PlusPlus) -> f32 {
        (rng.next_u32() >> 8) as f32 / (1u32 << 24) as f32
    }

    fn vec(rng: &mut Xoshiro256PlusPlus) -> Vec3A {
        Vec3A::new(unit(rng) * 2.0 - 1.0, unit(rng) * 2.0 - 1.0, unit(rng) * 2.0 - 1.0)
    }

    #[test]
    fn lanes_match_single_rays() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let mut hits = 0;
        for _ in 0..20_000 {
            let (a, b, c) = (vec(&mut rng), vec(&mut rng), vec(&mut rng));
            // Every other one a parallelogram, so both bounds on v are checked lane by lane.
            let tri = if rng.next_u32() % 2 == 0 { Tri::new(a, b, c, 0) } else { Tri::parallelogram(a, b, c, 0) };
            let mut lanes = Rays4::EMPTY;
            let mut rays = Vec::new();
            for lane in 0..4 {
                // Aim near the triangle so that about half the rays hit, some on its edges.
                let origin = vec(&mut rng) * 3.0;
                let target = tri.v0 + tri.e1 * unit(&mut rng) * 0.7 + tri.e2 * unit(&mut rng) * 0.7;
                let ray = Ray { origin, direction: (target - origin).normalize(), tmin: 1e-4, tmax: 10.0 };
                lanes.set(lane, &ray);
                rays.push(ray);
            }
            let mask = tri.hits4(&lanes);
            let block = Tri4::new(&[Tri::new(Vec3A::ZERO, Vec3A::X, Vec3A::Y, 1), tri]);
            for (lane, ray) in rays.iter().enumerate() {
                let single = tri.intersect(ray) < f32::INFINITY;
                assert_eq!(mask >> lane & 1 == 1, single, "lane {lane} of {tri:?} on {ray:?}");
                let t = tri.intersect(ray);
                let t4 = block.intersect(&Rays4::splat(ray));
                assert_eq!(t4[1].to_bits(), t.to_bits(), "Tri4 lane of {tri:?} on {ray:?}");
                assert_eq!(t4[0].to_bits(), Tri::new(Vec3A::ZERO, Vec3A::X, Vec3A::Y, 1).intersect(ray).to_bits());
                assert_eq!((t4[2], t4[3]), (f32::INFINITY, f32::INFINITY), "unused lanes never hit");
                hits += single as u32;
            }
        }
        assert!(hits > 20_000 && hits < 76_000, "{hits} of 80000 rays hit: the test should see both hits and misses");
    }

    /// Eight rays in AVX lanes ([`Rays8`]) are hit exactly where the same rays in two SSE
    /// groups ([`Rays4`]) are, and unused lanes never are.
    #[test]
    fn avx_groups_match_sse_groups() {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::avx_or_report_skip("avx_groups_match_sse_groups") {
            // SAFETY: AVX2 and FMA were just detected.
            unsafe { compare_groups() };
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn compare_groups() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
        let mut hits = 0;
        for round in 0..10_000 {
            let (a, b, c) = (vec(&mut rng), vec(&mut rng), vec(&mut rng));
            let tri = if round % 2 == 0 { Tri::new(a, b, c, 0) } else { Tri::parallelogram(a, b, c, 0) };
            let used = 1 + rng.next_u32() as usize % 8;
            let mut wide = Rays8::EMPTY;
            let mut narrow = [Rays4::EMPTY; 2];
            for lane in 0..used {
                let origin = vec(&mut rng) * 3.0;
                let target = tri.v0 + tri.e1 * unit(&mut rng) * 0.7 + tri.e2 * unit(&mut rng) * 0.7;
                let length = (target - origin).length() * (0.5 + unit(&mut rng));
                let ray = Ray { origin, direction: (target - origin).normalize(), tmin: 1e-4, tmax: length };
                RayGroup::set(&mut wide, lane, &ray);
                RayGroup::set(&mut narrow[lane / 4], lane % 4, &ray);
            }
            let expected = narrow[0].hits(&tri) | narrow[1].hits(&tri) << 4;
            assert_eq!(wide.hits(&tri), expected, "round {round}: {tri:?}");
            assert_eq!(expected >> used, 0, "unused lanes never hit");
            hits += expected.count_ones();
        }
        assert!(hits > 5_000, "only {hits} lane hits: the test rays are not meaningful");
    }

    /// A parallelogram is hit exactly where one of its two fan triangles is, away from the
    /// tolerance band along their edges, at the same distance up to rounding.
    #[test]
    fn parallelogram_covers_its_fan() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(8);
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..2_000 {
            let (a, b, d) = (vec(&mut rng), vec(&mut rng), vec(&mut rng));
            let c = b + d - a;
            let quad = Tri::parallelogram(a, b, d, 0);
            let fan = [Tri::new(a, b, c, 0), Tri::new(a, c, d, 0)];
            for _ in 0..20 {
                let origin = vec(&mut rng) * 3.0;
                // Aim at the parallelogram's plane, inside or just outside it.
                let (u, v) = (unit(&mut rng) * 1.4 - 0.2, unit(&mut rng) * 1.4 - 0.2);
                let target = a + (b - a) * u + (d - a) * v;
                let ray = Ray { origin, direction: (target - origin).normalize(), tmin: 1e-4, tmax: 10.0 };
                let on_edge = [u, v, 1.0 - u, 1.0 - v].iter().any(|e| e.abs() < 1e-3) || (u - v).abs() < 1e-3;
                let grazing = ray.direction.dot(quad.normal).abs() < 0.1;
                let skinny = (b - a).cross(d - a).length() < 0.1 * (b - a).length() * (d - a).length();
                if on_edge || grazing || skinny {
                    continue; // rounding decides there
                }
                let [t0, t1] = fan.map(|t| t.intersect(&ray));
                let t = quad.intersect(&ray);
                assert_eq!(t < f32::INFINITY, t0.min(t1) < f32::INFINITY, "{quad:?} on {ray:?}");
                if t < f32::INFINITY {
                    assert!((t - t0.min(t1)).abs() <= 1e-4 * t, "{t} against the fan's {t0} {t1}");
                    hits += 1;
                } else {
                    misses += 1;
                }
            }
        }
        assert!(hits > 5_000 && misses > 5_000, "{hits} hits and {misses} misses: both must be seen");
    }
}
