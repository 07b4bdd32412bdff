//! The wide BVH node and its ray–box tests: one ray against [`WIDTH`] child boxes, four per SSE
//! register ([`BoxRay`]) or all eight in one AVX2 register with FMA ([`AvxRay`], where the CPU
//! has it), and a packet of rays against the same boxes by interval arithmetic ([`BoxPacket`]).
//!
//! All tests are conservative: they may keep a box a ray misses, never drop one it enters.
//! Far distances are widened by [`MARGIN`] so that rounding in the slab test or in the triangle
//! test cannot cull a box holding a hit (flat boxes around axis-aligned walls are the rule in
//! radiosity scenes, so this matters).

use super::planar::NO_PLANE;
use super::triangle::splat3;
#[cfg(target_arch = "x86_64")]
use super::triangle::splat8;
use glam::{Vec3A, Vec4};

const _: () = assert!(std::mem::size_of::<Node>() == 256, "a node is four cache lines");

/// Relative widening of every far distance (and of the current nearest hit) in box tests.
pub const MARGIN: f32 = 1.0 / 4096.0;

/// A child slot: an inner node, or a leaf (bit 31): `count` primitives in lanes `0..count` of
/// the leaf blocks from `block` on (four per block).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Child(u32);

const LEAF_BIT: u32 = 1 << 31;
/// Bits of a leaf's triangle count.
const COUNT_BITS: u32 = 4;
/// The largest primitive count of one leaf (two blocks of four: one AVX register's lanes).
pub const MAX_LEAF: u32 = 8;
/// The largest block index a leaf can name (so at most about 537 M triangles).
pub const MAX_BLOCK: u32 = (1 << (31 - COUNT_BITS)) - 1;

impl Child {
    /// An empty slot; its box is empty too, and [`Node::valid`] excludes it.
    pub const EMPTY: Child = Child(u32::MAX);

    pub fn inner(index: u32) -> Child {
        assert!(index < LEAF_BIT, "node index {index} overflows the child encoding");
        Child(index)
    }

    pub fn leaf(block: u32, count: u32) -> Child {
        assert!((1..=MAX_LEAF).contains(&count), "a leaf holds 1..={MAX_LEAF} primitives, not {count}");
        assert!(block <= MAX_BLOCK, "leaf block {block} overflows the leaf encoding");
        Child(LEAF_BIT | block << COUNT_BITS | count)
    }

    /// A leaf's `(block, triangle count)`, or the node index of an inner child.
    #[inline(always)]
    pub fn decode(self) -> Result<(usize, usize), usize> {
        if self.0 & LEAF_BIT != 0 {
            Ok((((self.0 & !LEAF_BIT) >> COUNT_BITS) as usize, (self.0 & ((1 << COUNT_BITS) - 1)) as usize))
        } else {
            Err(self.0 as usize)
        }
    }
}

/// Children per node.
pub const WIDTH: usize = 8;
/// SSE registers per row of child bounds.
const HALVES: usize = WIDTH / 4;

/// [`WIDTH`] child boxes in structure-of-arrays form and their slots, cache-line aligned.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(64))]
pub struct Node {
    /// `[min x, min y, min z, max x, max y, max z]`, one lane per child, four per register.
    pub bounds: [[Vec4; HALVES]; 6],
    pub children: [Child; WIDTH],
    /// Bit `i` is set when slot `i` is used.
    pub valid: u32,
    /// Bit `i` is set when slot `i` is a leaf.
    pub leaves: u32,
    /// The plane class whose plane excludes every primitive below slot `i`, or [`NO_PLANE`]
    /// (`planar.rs`).
    pub planes: [u16; WIDTH],
}

impl Node {
    pub fn empty() -> Node {
        let (lo, hi) = ([Vec4::splat(f32::INFINITY); HALVES], [Vec4::splat(f32::NEG_INFINITY); HALVES]);
        Node {
            bounds: [lo, lo, lo, hi, hi, hi],
            children: [Child::EMPTY; WIDTH],
            valid: 0,
            leaves: 0,
            planes: [NO_PLANE; WIDTH],
        }
    }

    pub fn set(&mut self, slot: usize, min: Vec3A, max: Vec3A, child: Child) {
        for axis in 0..3 {
            self.bounds[axis][slot / 4][slot % 4] = min[axis];
            self.bounds[axis + 3][slot / 4][slot % 4] = max[axis];
        }
        self.children[slot] = child;
        self.valid |= 1 << slot;
        self.leaves |= (child.decode().is_ok() as u32) << slot;
    }

    /// The node index of the inner child in `slot`: inner children fill the first slots and
    /// lie side by side from slot 0's (`build.rs`; [`Node::inner_children_side_by_side`] is
    /// checked for every node at build). Meaningful only for an inner slot.
    #[inline(always)]
    pub fn inner_child(&self, slot: usize) -> u32 {
        self.children[0].0 + slot as u32
    }

    /// Whether the inner children fill slots `0..k` and are the nodes `first..first + k`.
    pub fn inner_children_side_by_side(&self) -> bool {
        let inner = self.valid & !self.leaves;
        let k = inner.count_ones() as usize;
        inner == (1u32 << k) - 1
            && (0..k).all(|slot| self.children[slot] == Child::inner(self.children[0].0 + slot as u32))
    }

    /// Moves the children's indices: inner node `i` to `place(i)`, leaf blocks on by `blocks`.
    pub fn relocate(&mut self, place: impl Fn(u32) -> u32, blocks: u32) {
        for slot in (0..WIDTH).filter(|slot| self.valid >> slot & 1 == 1) {
            self.children[slot] = match self.children[slot].decode() {
                Ok((block, count)) => Child::leaf(block as u32 + blocks, count as u32),
                Err(index) => Child::inner(place(index as u32)),
            };
        }
    }
}

/// A single-ray test of a node's child boxes: the mask of boxes the ray is inside of somewhere
/// in `[t_min, t_max]`, and their entry distances (at least `t_min`) by slot. Implementations
/// may round differently (FMA or not) but are all conservative, so answers never depend on
/// which one ran.
pub trait BoxTest {
    /// `t_min`: where the ray's hits begin. Boxes it leaves before then are culled, such as
    /// the flat box of the wall a walk ray starts on, which it leaves within its backoff.
    fn new(origin: Vec3A, direction: Vec3A, t_min: f32) -> Self;
    fn hit(&self, node: &Node, t_max: f32) -> (u32, [f32; WIDTH]);
}

impl BoxTest for BoxRay {
    #[inline(always)]
    fn new(origin: Vec3A, direction: Vec3A, t_min: f32) -> Self {
        let inv = direction.recip();
        let (near, far) = slab_rows(inv);
        BoxRay { t_min: Vec4::splat(t_min), origin: splat3(origin), inv: splat3(inv), near, far }
    }

    /// Four boxes per SSE register.
    #[inline(always)]
    fn hit(&self, node: &Node, t_max: f32) -> (u32, [f32; WIDTH]) {
        let mut mask = 0;
        let mut entries = [0.0; WIDTH];
        for half in 0..HALVES {
            let mut near = self.t_min;
            let mut far = Vec4::splat(t_max);
            for axis in 0..3 {
                let t0 = (node.bounds[self.near[axis]][half] - self.origin[axis]) * self.inv[axis];
                let t1 = (node.bounds[self.far[axis]][half] - self.origin[axis]) * self.inv[axis];
                // max/min keep their second operand when the first is NaN (0 * inf: the origin
                // on a slab plane of a parallel ray), so a NaN slab constrains nothing.
                near = t0.max(near);
                far = t1.min(far);
            }
            mask |= near.cmple(far * (1.0 + MARGIN)).bitmask() << (4 * half);
            entries[4 * half..4 * half + 4].copy_from_slice(&near.to_array());
        }
        (mask & node.valid, entries)
    }
}

/// The ray of [`BoxRay`] for AVX2 + FMA: all eight boxes in one register per slab, with
/// `t = b (1/d) - o (1/d)` fused, and the slabs combined as a tree
/// (`max(max(x, y), max(z, t_min))`), which shortens a node test's chain of dependent
/// operations. The far distance is widened by [`MARGIN`] once, after the slabs are combined:
/// the ray then holds seven registers, not thirteen (with the far slabs' own widened `1/d` and
/// `o/d`, the walk that inlines the traversal spilled them to the stack and reloaded them at
/// every node). Only constructed where the CPU has both features.
#[cfg(target_arch = "x86_64")]
pub struct AvxRay {
    t_min: std::arch::x86_64::__m256,
    inv: [std::arch::x86_64::__m256; 3],
    origin_inv: [std::arch::x86_64::__m256; 3],
}

#[cfg(target_arch = "x86_64")]
const _: () = assert!(WIDTH == 8, "AvxRay tests eight children per register");

#[cfg(target_arch = "x86_64")]
impl BoxTest for AvxRay {
    #[inline(always)]
    fn new(origin: Vec3A, direction: Vec3A, t_min: f32) -> Self {
        use std::arch::x86_64::_mm256_set1_ps;
        let inv = direction.recip();
        // An axis whose o/d is not finite (d = 0, or so small that o/d overflows) gets NaN for
        // it, which makes both of its planes' distances NaN in `hit`: that slab then constrains
        // nothing (conservative), where a lone infinite or NaN distance could not be ordered.
        let origin_inv = origin * inv;
        let origin_inv = Vec3A::select(origin_inv.is_finite_mask(), origin_inv, Vec3A::NAN);
        // SAFETY (all intrinsics here and in `hit`): callers run only after detecting AVX2 and
        // FMA (`Accel::build`), inside `#[target_feature(enable = "avx2,fma")]` functions.
        unsafe { AvxRay { t_min: _mm256_set1_ps(t_min), inv: splat8(inv), origin_inv: splat8(origin_inv) } }
    }

    #[inline(always)]
    fn hit(&self, node: &Node, t_max: f32) -> (u32, [f32; WIDTH]) {
        use std::arch::x86_64::*;
        unsafe {
            let row = |r: usize| _mm256_load_ps(node.bounds[r].as_ptr() as *const f32);
            // Both planes of each slab, ordered by min/max rather than picked by the sign of
            // 1/d: the loads then sit at fixed offsets of the node, and the ray needs no row
            // indices (six registers fewer in the walk that inlines the traversal). With 1/d and
            // o/d finite, `b/d - o/d` is never NaN and its one rounding is monotonic in `b`, so
            // the lesser distance is the one the sign of 1/d would pick. Otherwise o/d is NaN
            // (`new`), and both distances, their min and their max are NaN.
            let slab = |a: usize| {
                let lo = _mm256_fmsub_ps(row(a), self.inv[a], self.origin_inv[a]);
                let hi = _mm256_fmsub_ps(row(a + 3), self.inv[a], self.origin_inv[a]);
                (_mm256_min_ps(lo, hi), _mm256_max_ps(lo, hi))
            };
            let (x, y, z) = (slab(0), slab(1), slab(2));
            let (t0, t1) = ([x.0, y.0, z.0], [x.1, y.1, z.1]);
            // A NaN slab constrains nothing: max/min return their second operand when either is
            // NaN, so a NaN in x or y drops at most those slabs (more boxes kept), and
            // `t_min`/`t_max` are never NaN. An empty slot's inverted box gives infinities that
            // span everything here; `valid` drops it.
            let near = _mm256_max_ps(_mm256_max_ps(t0[0], t0[1]), _mm256_max_ps(t0[2], self.t_min));
            let far = _mm256_min_ps(_mm256_min_ps(t1[0], t1[1]), _mm256_min_ps(t1[2], _mm256_set1_ps(t_max)));
            let far = _mm256_mul_ps(far, _mm256_set1_ps(1.0 + MARGIN));
            let mask = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(near, far)) as u32;
            let mut entries = [0.0f32; WIDTH];
            _mm256_storeu_ps(entries.as_mut_ptr(), near);
            (mask & node.valid, entries)
        }
    }
}

/// A ray prepared for box tests: origin and reciprocal direction splatted, and which bound is
/// the near one per axis.
pub struct BoxRay {
    t_min: Vec4,
    origin: [Vec4; 3],
    inv: [Vec4; 3],
    near: [usize; 3],
    far: [usize; 3],
}

/// The rows of [`Node::bounds`] holding each axis's near and far planes for a ray of reciprocal
/// direction `inv`. The sign of 1/d, not of d, decides, so that d = -0 (1/d = -inf) is
/// consistent.
#[inline(always)]
fn slab_rows(inv: Vec3A) -> ([usize; 3], [usize; 3]) {
    let negative = [inv.x < 0.0, inv.y < 0.0, inv.z < 0.0];
    (std::array::from_fn(|a| a + 3 * negative[a] as usize), std::array::from_fn(|a| a + 3 * !negative[a] as usize))
}

/// A packet of rays from one origin whose directions agree in sign per axis, prepared for the
/// interval box test: per axis the least and greatest `1/d`, and one distance interval
/// covering every ray's; and a box holding every segment (the hull's bounds), which culls the
/// boxes beside or beyond the packet's ends that the interval test keeps.
pub struct BoxPacket {
    origin: [Vec4; 3],
    hull_lo: [Vec4; 3],
    hull_hi: [Vec4; 3],
    inv_lo: [Vec4; 3],
    inv_hi: [Vec4; 3],
    near: [usize; 3],
    far: [usize; 3],
    t_min: f32,
    t_max: f32,
}

/// An interval box test of a packet against a node's children ([`BoxPacket`] on SSE,
/// [`AvxPacket`] with all eight children per AVX register); both conservative.
pub trait PacketTest {
    fn new(packet: BoxPacket) -> Self;
    fn hit(&self, node: &Node) -> u32;
}

impl PacketTest for BoxPacket {
    #[inline(always)]
    fn new(packet: BoxPacket) -> Self {
        packet
    }

    /// A packet of rays from one origin against the boxes: the mask of boxes that some ray of
    /// the packet may enter within its distance interval.
    #[inline(always)]
    fn hit(&self, node: &Node) -> u32 {
        let mut mask = 0;
        for half in 0..HALVES {
            let mut near = Vec4::splat(self.t_min);
            let mut far = Vec4::splat(self.t_max);
            for axis in 0..3 {
                let a = node.bounds[self.near[axis]][half] - self.origin[axis];
                let b = node.bounds[self.far[axis]][half] - self.origin[axis];
                // The entry distance is linear in 1/d: its least value over the packet's
                // interval of 1/d is at an end, and likewise the greatest exit distance.
                let t0 = (a * self.inv_lo[axis]).min(a * self.inv_hi[axis]);
                let t1 = (b * self.inv_lo[axis]).max(b * self.inv_hi[axis]);
                near = t0.max(near);
                far = t1.min(far);
            }
            let overlap = (0..3).fold(near.cmple(far * (1.0 + MARGIN)), |inside, axis| {
                inside
                    & node.bounds[axis][half].cmple(self.hull_hi[axis])
                    & node.bounds[axis + 3][half].cmpge(self.hull_lo[axis])
            });
            mask |= overlap.bitmask() << (4 * half);
        }
        mask & node.valid
    }
}

/// [`BoxPacket`] in AVX registers. Only constructed where the CPU has AVX2 (`Accel::build`).
#[cfg(target_arch = "x86_64")]
pub struct AvxPacket {
    origin: [std::arch::x86_64::__m256; 3],
    hull_lo: [std::arch::x86_64::__m256; 3],
    hull_hi: [std::arch::x86_64::__m256; 3],
    inv_lo: [std::arch::x86_64::__m256; 3],
    inv_hi: [std::arch::x86_64::__m256; 3],
    near: [usize; 3],
    far: [usize; 3],
    t_min: std::arch::x86_64::__m256,
    t_max: std::arch::x86_64::__m256,
}

#[cfg(target_arch = "x86_64")]
impl PacketTest for AvxPacket {
    #[inline(always)]
    fn new(packet: BoxPacket) -> Self {
        use std::arch::x86_64::_mm256_set1_ps;
        // SAFETY (all intrinsics here and in `hit`): only inside functions compiled with
        // `#[target_feature(enable = "avx2,fma")]`, called after detecting both.
        unsafe {
            let wide = |v: [Vec4; 3]| [_mm256_set1_ps(v[0].x), _mm256_set1_ps(v[1].x), _mm256_set1_ps(v[2].x)];
            AvxPacket {
                origin: wide(packet.origin),
                hull_lo: wide(packet.hull_lo),
                hull_hi: wide(packet.hull_hi),
                inv_lo: wide(packet.inv_lo),
                inv_hi: wide(packet.inv_hi),
                near: packet.near,
                far: packet.far,
                t_min: _mm256_set1_ps(packet.t_min),
                t_max: _mm256_set1_ps(packet.t_max),
            }
        }
    }

    /// [`BoxPacket`]'s test on all eight children at once, the same operations.
    #[inline(always)]
    fn hit(&self, node: &Node) -> u32 {
        use std::arch::x86_64::*;
        unsafe {
            let row = |r: usize| _mm256_load_ps(node.bounds[r].as_ptr() as *const f32);
            let (mut near, mut far) = (self.t_min, self.t_max);
            for axis in 0..3 {
                let a = _mm256_sub_ps(row(self.near[axis]), self.origin[axis]);
                let b = _mm256_sub_ps(row(self.far[axis]), self.origin[axis]);
                let t0 = _mm256_min_ps(_mm256_mul_ps(a, self.inv_lo[axis]), _mm256_mul_ps(a, self.inv_hi[axis]));
                let t1 = _mm256_max_ps(_mm256_mul_ps(b, self.inv_lo[axis]), _mm256_mul_ps(b, self.inv_hi[axis]));
                near = _mm256_max_ps(t0, near);
                far = _mm256_min_ps(t1, far);
            }
            let far = _mm256_mul_ps(far, _mm256_set1_ps(1.0 + MARGIN));
            let mut inside = _mm256_cmp_ps::<_CMP_LE_OQ>(near, far);
            for axis in 0..3 {
                let below = _mm256_cmp_ps::<_CMP_LE_OQ>(row(axis), self.hull_hi[axis]);
                let above = _mm256_cmp_ps::<_CMP_GE_OQ>(row(axis + 3), self.hull_lo[axis]);
                inside = _mm256_and_ps(inside, _mm256_and_ps(below, above));
            }
            _mm256_movemask_ps(inside) as u32 & node.valid
        }
    }
}

impl BoxPacket {
    /// `inv`: the least and the greatest reciprocal direction of the rays per axis, of one sign
    /// per axis (the caller groups rays so); `hull`: a box (lower and upper corner) holding
    /// every point where the packet's hits may lie.
    pub fn new(origin: Vec3A, inv: (Vec3A, Vec3A), t_min: f32, t_max: f32, hull: (Vec3A, Vec3A)) -> BoxPacket {
        let (near, far) = slab_rows(inv.0);
        assert!(slab_rows(inv.1) == (near, far), "a packet mixes direction signs");
        BoxPacket {
            origin: splat3(origin),
            hull_lo: splat3(hull.0),
            hull_hi: splat3(hull.1),
            inv_lo: splat3(inv.0),
            inv_hi: splat3(inv.1),
            near,
            far,
            t_min,
            t_max,
        }
    }
}
