//! The leaf test: one ray against a leaf's one or two [`Tri4`] blocks (up to eight primitives),
//! four lanes at a time on SSE ([`SseLeaf`]) or all eight in one AVX register ([`AvxLeaf`]).
//! Both perform [`super::triangle::Tri::intersect`]'s IEEE operations lane by lane (no fused
//! multiply-adds), so every lane's `t` is bit for bit the scalar reference's (tested in
//! `tests::avx_lanes_match_sse_lanes`).

#[cfg(target_arch = "x86_64")]
use super::triangle::{moller8, splat8};
use super::triangle::{Ray, Rays4, Tri4};
use super::Plane;
use glam::Vec4;

/// Blocks a leaf may span.
pub const MAX_BLOCKS: usize = 2;

/// One ray prepared for leaf tests.
pub trait LeafTest {
    fn new(ray: &Ray) -> Self;
    /// `t` per lane of `blocks` (lanes `4 b..4 b + 4` from `blocks[b]`; `INFINITY` for a miss or
    /// a missing block) and the mask of lanes hit at `t <= best`.
    fn hits(&self, blocks: &[Tri4], best: f32) -> ([f32; 4 * MAX_BLOCKS], u32);
    /// The lanes of `blocks` whose primitive lies in `plane` (within `eps`): the lanes of
    /// [`super::excluded_lanes`], with the same operations lane by lane. A property of the
    /// blocks alone (no ray), here so that it takes the same instruction set as the hits.
    fn excluded(blocks: &[Tri4], plane: &Plane, eps: f32) -> u32;
}

/// Four lanes per SSE register: the blocks one after the other.
pub struct SseLeaf(Rays4);

impl LeafTest for SseLeaf {
    #[inline(always)]
    fn new(ray: &Ray) -> Self {
        SseLeaf(Rays4::splat(ray))
    }

    #[inline(always)]
    fn hits(&self, blocks: &[Tri4], best: f32) -> ([f32; 4 * MAX_BLOCKS], u32) {
        // Not asserted (one test per leaf a ray visits): more than MAX_BLOCKS blocks would
        // overrun `ts` and panic on its bounds check; none would report no hit.
        let mut ts = [f32::INFINITY; 4 * MAX_BLOCKS];
        let mut mask = 0;
        for (b, block) in blocks.iter().enumerate() {
            let t = block.intersect(&self.0);
            mask |= (t.cmplt(Vec4::INFINITY) & t.cmple(Vec4::splat(best))).bitmask() << (4 * b);
            ts[4 * b..4 * b + 4].copy_from_slice(&t.to_array());
        }
        (ts, mask)
    }

    #[inline(always)]
    fn excluded(blocks: &[Tri4], plane: &Plane, eps: f32) -> u32 {
        super::excluded_lanes(blocks, plane, eps)
    }
}

/// All eight lanes in one AVX register: a second block fills the upper half. Only constructed
/// where the CPU has AVX2 (`Accel::build`).
#[cfg(target_arch = "x86_64")]
pub struct AvxLeaf {
    origin: [std::arch::x86_64::__m256; 3],
    direction: [std::arch::x86_64::__m256; 3],
    tmin: std::arch::x86_64::__m256,
    tmax: std::arch::x86_64::__m256,
}

#[cfg(target_arch = "x86_64")]
impl LeafTest for AvxLeaf {
    #[inline(always)]
    fn new(ray: &Ray) -> Self {
        use std::arch::x86_64::_mm256_set1_ps;
        // SAFETY (all intrinsics here): constructed and used only inside functions compiled
        // with `#[target_feature(enable = "avx2,fma")]`, called after detecting both.
        unsafe {
            AvxLeaf {
                origin: splat8(ray.origin),
                direction: splat8(ray.direction),
                tmin: _mm256_set1_ps(ray.tmin),
                tmax: _mm256_set1_ps(ray.tmax),
            }
        }
    }

    #[inline(always)]
    fn hits(&self, blocks: &[Tri4], best: f32) -> ([f32; 4 * MAX_BLOCKS], u32) {
        use std::arch::x86_64::*;
        let (a, b, two) = halves(blocks);
        let upper = if two { -1 } else { 0 };
        // SAFETY: as in `new`.
        unsafe {
            let pair = |row: fn(&Tri4) -> &[Vec4; 3]| pair_rows(a, b, row);
            let (v0, e1, e2) = (pair(|x| &x.v0), pair(|x| &x.e1), pair(|x| &x.e2));
            let w = _mm256_set_m128(b.w.into(), a.w.into());
            let (t, hit) = moller8(self.origin, self.direction, [v0, e1, e2], w, self.tmin, self.tmax);
            let hit =
                _mm256_and_ps(hit, _mm256_castsi256_ps(_mm256_set_epi32(upper, upper, upper, upper, -1, -1, -1, -1)));
            let t = _mm256_blendv_ps(_mm256_set1_ps(f32::INFINITY), t, hit);
            let mut ts = [0.0f32; 4 * MAX_BLOCKS];
            _mm256_storeu_ps(ts.as_mut_ptr(), t);
            let within = _mm256_and_ps(hit, _mm256_cmp_ps::<_CMP_LE_OQ>(t, _mm256_set1_ps(best)));
            (ts, _mm256_movemask_ps(within) as u32)
        }
    }

    /// [`Tri4::in_plane`] of both blocks in one register: a leaf's hits are asked about in one
    /// eight-lane test rather than two four-lane ones.
    #[inline(always)]
    fn excluded(blocks: &[Tri4], plane: &Plane, eps: f32) -> u32 {
        use std::arch::x86_64::*;
        let (a, b, two) = halves(blocks);
        let lanes = if two { 0xff } else { 0x0f };
        // SAFETY: as in `new`.
        unsafe {
            let (normals, v0) = (pair_rows(a, b, |x| &x.normal), pair_rows(a, b, |x| &x.v0));
            let normal = splat8(plane.normal);
            let abs = |x| _mm256_andnot_ps(_mm256_set1_ps(-0.0), x);
            let parallel = _mm256_cmp_ps::<_CMP_GT_OQ>(abs(dot8(normals, normal)), _mm256_set1_ps(super::PARALLEL));
            let offset = _mm256_sub_ps(dot8(normal, v0), _mm256_set1_ps(plane.offset));
            let near = _mm256_cmp_ps::<_CMP_LT_OQ>(abs(offset), _mm256_set1_ps(eps));
            _mm256_movemask_ps(_mm256_and_ps(parallel, near)) as u32 & lanes
        }
    }
}

/// A leaf's blocks as the two halves of the AVX registers, and whether there are two: a leaf of
/// one block takes it in both halves, and the callers mask the upper half's lanes off (the
/// ray's state then stays eight AVX registers, with no SSE copy of it beside them).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn halves(blocks: &[Tri4]) -> (&Tri4, &Tri4, bool) {
    match blocks {
        [a] => (a, a, false),
        [a, b] => (a, b, true),
        _ => unreachable!("a leaf spans one or two blocks"),
    }
}

/// One row of `a` in the lower half of each register and of `b` in the upper.
///
/// # Safety
/// Only inside functions compiled with AVX.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pair_rows(a: &Tri4, b: &Tri4, row: fn(&Tri4) -> &[Vec4; 3]) -> [std::arch::x86_64::__m256; 3] {
    use std::arch::x86_64::_mm256_set_m128;
    std::array::from_fn(|axis| _mm256_set_m128(row(b)[axis].into(), row(a)[axis].into()))
}

/// `x . y` lane by lane, in [`super::triangle::dot`]'s order (no fused multiply-adds).
///
/// # Safety
/// Only inside functions compiled with AVX.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn dot8(x: [std::arch::x86_64::__m256; 3], y: [std::arch::x86_64::__m256; 3]) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::{_mm256_add_ps, _mm256_mul_ps};
    _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(x[0], y[0]), _mm256_mul_ps(x[1], y[1])), _mm256_mul_ps(x[2], y[2]))
}

// The AVX2 leaf test against the SSE one: x86_64 only.
#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::bvh::triangle::Tri;
    use glam::Vec3A;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn point(rng: &mut Xoshiro256PlusPlus) -> Vec3A {
        let mut unit = || (rng.next_u32() >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
        Vec3A::new(unit(), unit(), unit())
    }

    /// Both leaf tests give the same `t` bits and masks on every lane, for leaves of one block
    /// and of two, triangles and parallelograms, with and without a bound on `t`.
    #[test]
    fn avx_lanes_match_sse_lanes() {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::avx_or_report_skip("avx_lanes_match_sse_lanes") {
            // SAFETY: AVX2 and FMA were just detected.
            unsafe { compare_avx_with_sse() };
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn compare_avx_with_sse() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(17);
        let mut hits = 0;
        for round in 0..20_000 {
            let prims: Vec<Tri> = (0..1 + rng.next_u32() % 8)
                .map(|i| {
                    let (a, b, c) = (point(&mut rng), point(&mut rng), point(&mut rng));
                    if rng.next_u32() % 2 == 0 {
                        Tri::new(a, b, c, i)
                    } else {
                        Tri::parallelogram(a, b, c, i)
                    }
                })
                .collect();
            let blocks: Vec<Tri4> = prims.chunks(4).map(Tri4::new).collect();
            let origin = point(&mut rng) * 4.0;
            let target = prims[0].v0 + prims[0].e1 * 0.3 + prims[0].e2 * 0.3 + point(&mut rng) * 0.5;
            let ray = Ray { origin, direction: (target - origin).normalize(), tmin: 0.01, tmax: 10.0 };
            let best = if round % 3 == 0 { f32::INFINITY } else { 1.0 + point(&mut rng).x * 4.0 };
            let (sse, avx) = (SseLeaf::new(&ray).hits(&blocks, best), AvxLeaf::new(&ray).hits(&blocks, best));
            assert_eq!(sse.1, avx.1, "masks of round {round}");
            assert_eq!(sse.0.map(f32::to_bits), avx.0.map(f32::to_bits), "t of round {round}");
            hits += sse.1.count_ones();
        }
        assert!(hits > 5_000, "only {hits} lane hits: the test rays are not meaningful");
    }

    /// The AVX leaf test excludes the same lanes as `excluded_lanes`, for leaves of one block and
    /// of two, against planes through a primitive (its own, tilted, shifted by about the
    /// tolerance) and random ones.
    #[test]
    fn avx_exclusion_matches_the_blocks() {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::avx_or_report_skip("avx_exclusion_matches_the_blocks") {
            // SAFETY: AVX2 and FMA were just detected.
            unsafe { compare_exclusions() };
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn compare_exclusions() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(23);
        let eps = 1e-3;
        let (mut excluded, mut kept) = (0, 0);
        for round in 0..20_000 {
            let (a, b, c) = (point(&mut rng), point(&mut rng), point(&mut rng));
            // Every other primitive shares the first one's plane, up to a small tilt or shift.
            let prims: Vec<Tri> = (0..1 + rng.next_u32() % 8)
                .map(|i| {
                    let shift = if i % 2 == 0 { Vec3A::ZERO } else { Vec3A::splat(point(&mut rng).x * 4e-3) };
                    Tri::new(a + point(&mut rng) * 0.2 + shift, b + shift, c + shift, i)
                })
                .collect();
            let blocks: Vec<Tri4> = prims.chunks(4).map(Tri4::new).collect();
            let normal = match round % 3 {
                0 => prims[0].normal,
                1 => (prims[0].normal + point(&mut rng) * 1e-2).normalize(),
                _ => point(&mut rng).normalize(),
            };
            let plane = Plane::new(normal.into(), (prims[0].v0 + normal * point(&mut rng).x * 4e-3).into());
            let lanes = (1u32 << prims.len()) - 1;
            let want = crate::bvh::excluded_lanes(&blocks, &plane, eps) & lanes;
            assert_eq!(AvxLeaf::excluded(&blocks, &plane, eps), want, "AVX, round {round}");
            excluded += want.count_ones();
            kept += lanes.count_ones() - want.count_ones();
        }
        assert!(excluded > 5_000 && kept > 5_000, "{excluded} lanes excluded, {kept} kept: not a meaningful mix");
    }
}
