//! Ray queries over the patches: nearest hit and any-hit occlusion, on our own wide BVH
//! (8 children per node, built top-down by binned SAH in `sah.rs` and `build.rs`), traversed
//! with SSE or AVX2 box tests (`node.rs`) and SIMD Möller–Trumbore tests of triangles and
//! parallelograms (`triangle.rs`);
//! the shadow rays of one path vertex are traced together as packets (`packet.rs`).
//!
//! Answers are functions of the triangle tests alone: box tests are conservative (`node.rs`),
//! and the nearest hit is the least `(t, patch)` over all triangles that pass, so ties between
//! triangles at one distance (shared edges overlap by the barycentric tolerance) do not depend
//! on the tree or the order of traversal. `tests::queries_match_brute_force` checks this
//! against a loop over every triangle.
//!
//! Every ray starts `backoff` (`2e-4 + 1e-6 scale`) *behind* its true origin, with `tmin = backoff`,
//! so that output bits stay those of earlier engine versions (`docs/engine-notes.md#backoff`).
//!
//! Self-hits are rejected by plane, not by distance: a hit on a triangle coplanar with the
//! surface a ray leaves (the source patch and its coplanar neighbours, or the light's plane) is
//! ignored, since a ray leaving a plane cannot truly hit that plane again. Near-corner hits at
//! any distance are kept. The plane a ray leaving a patch ignores is its plane class's
//! ([`Accel::patch_planes`]), which also culls, untested, the node slots whose primitives it
//! excludes, every one (`planar.rs`): the wall a ray leaves, whose boxes it starts in.

mod build;
mod leaf;
mod node;
mod packet;
mod planar;
mod sah;
mod triangle;

pub use packet::{PacketScratch, ShadowTarget};

use crate::scene::Scene;
use crate::simd::use_avx;
use glam::{Vec3, Vec3A, Vec4};
use leaf::{LeafTest, SseLeaf};
use node::{BoxRay, BoxTest, Node, MARGIN, WIDTH};
use planar::{PlaneClasses, NO_PLANE};
use triangle::{Ray, Tri, Tri4};

/// `|n_tri . n_plane|` above this counts as parallel for plane exclusion.
const PARALLEL: f32 = 0.99999;

/// Entries of a traversal stack; [`Accel::build`] checks that the tree never needs more. Below
/// 2^32 primitives a tree is at most `sah::SAH_DEPTH + 11` levels deep (median splits into 8
/// equal children from that depth on), and a traversal keeps at most 7 siblings per level.
const STACK: usize = 256;
const _: () = assert!((sah::SAH_DEPTH + 11) * (WIDTH - 1) <= STACK);

/// The scene's primitives: a patch that is a parallelogram as one, any other as its triangles
/// (its fan, or its ears if it is not convex), each with the patch's index.
fn primitives(scene: &Scene) -> Vec<Tri> {
    let mut tris = Vec::new();
    for (index, patch) in scene.patches.iter().enumerate() {
        let v = &patch.vertices;
        if patch.ears.is_none() && is_parallelogram(v) {
            tris.push(Tri::parallelogram(v[0].into(), v[1].into(), v[3].into(), index as u32));
            continue;
        }
        for [a, b, c] in patch.triangles() {
            tris.push(Tri::new(a.into(), b.into(), c.into(), index as u32));
        }
    }
    tris
}

/// Whether the quadrilateral `v0 v1 v2 v3` is a parallelogram: `v2` lies within the triangle
/// test's own tolerance (`BARY_EPS` of the patch's size) of `v1 + v3 - v0`, so that the
/// parallelogram test covers the patch's fan up to the overlap the fan already grants along its
/// edges. Grid cells of rectangular faces are exact (their corners are grid points).
fn is_parallelogram(v: &[Vec3]) -> bool {
    if v.len() != 4 {
        return false;
    }
    let [a, b, c, d] = [v[0], v[1], v[2], v[3]].map(|p| p.as_dvec3());
    let size = (b - a).length().max((d - a).length());
    (b + d - a - c).length() <= triangle::BARY_EPS as f64 * size
}

/// Whether `plane` excludes `tri`: they are parallel, and `tri` lies within `plane_eps` of it.
#[inline(always)]
fn excludes(plane: &Plane, tri: &Tri, plane_eps: f32) -> bool {
    // Dot products spelled out in the SIMD lanes' order, so that every platform agrees.
    triangle::dot(tri.normal, plane.normal).abs() > PARALLEL
        && (triangle::dot(plane.normal, tri.v0) - plane.offset).abs() < plane_eps
}

/// `Accel::excluded` for the four lanes of a block, with the plane tolerance `plane_eps`.
#[inline(always)]
fn excluded_block(block: &Tri4, plane: &Plane, plane_eps: f32) -> u32 {
    block.in_plane(triangle::splat3(plane.normal), Vec4::splat(plane.offset), Vec4::splat(plane_eps))
}

/// [`excluded_block`] for the lanes of a leaf's blocks (lanes `4 b..` from block `b`).
#[inline(always)]
fn excluded_lanes(blocks: &[Tri4], plane: &Plane, plane_eps: f32) -> u32 {
    blocks.iter().enumerate().fold(0, |mask, (b, block)| mask | excluded_block(block, plane, plane_eps) << (4 * b))
}

/// The blocks of the leaf of `count` primitives starting at block `first`.
#[inline(always)]
fn leaf_of(blocks: &[Tri4], first: usize, count: usize) -> &[Tri4] {
    &blocks[first..first + count.div_ceil(4)]
}

/// The inner child in the lowest slot of `inner` (which loses that slot), as `(node, entry
/// distance)` with the slots' entry distances `near`.
#[inline(always)]
fn take_inner(node: &Node, inner: &mut u32, near: &[f32; WIDTH]) -> (u32, f32) {
    let slot = inner.trailing_zeros() as usize;
    *inner &= *inner - 1;
    // No load between the hit mask and the child's index (the traversal's critical chain).
    (node.inner_child(slot), near[slot])
}

/// Sorts up to [`WIDTH`] `(node, entry distance)` pairs farthest first.
#[inline(always)]
fn sort_far_to_near(pairs: &mut [(u32, f32)]) {
    for i in 1..pairs.len() {
        let mut j = i;
        while j > 0 && pairs[j - 1].1 < pairs[j].1 {
            pairs.swap(j - 1, j);
            j -= 1;
        }
    }
}

/// A traversal stack of at most [`STACK`] entries, left uninitialised: zeroing its 2 KiB cost
/// the release build (16 codegen units) a third of its ray rate, where LLVM turned the
/// construction of an array of `MaybeUninit` and a zero length into one 2,056-byte `memset`
/// per ray. One uninitialised array, with the length kept apart, leaves nothing to fill.
struct Stack<T: Copy> {
    len: usize,
    entries: std::mem::MaybeUninit<[T; STACK]>,
}

impl<T: Copy> Stack<T> {
    #[inline(always)]
    fn new() -> Self {
        Stack { len: 0, entries: std::mem::MaybeUninit::uninit() }
    }

    #[inline(always)]
    fn push(&mut self, entry: T) {
        // Build checks that no traversal needs more than STACK entries; this checks anyway.
        assert!(self.len < STACK, "traversal stack overflow");
        // SAFETY: `len < STACK`, so the write stays inside the array.
        unsafe { (self.entries.as_mut_ptr() as *mut T).add(self.len).write(entry) };
        self.len += 1;
    }

    #[inline(always)]
    fn pop(&mut self) -> Option<T> {
        self.len = self.len.checked_sub(1)?;
        // SAFETY: entries[..len + 1] were all written by `push` before this pop.
        Some(unsafe { (self.entries.as_ptr() as *const T).add(self.len).read() })
    }
}

/// A plane `normal . x = offset` whose coplanar triangles a ray ignores.
#[derive(Clone, Copy, Debug)]
pub struct Plane {
    pub normal: Vec3A,
    pub offset: f32,
    /// The id of the plane class it is the plane of, whose flat subtrees a ray ignoring it
    /// culls whole ([`Accel::patch_planes`], [`Accel::plane`]; `planar.rs`), or none: a plane
    /// made by [`Plane::new`] culls nothing but excludes the same triangles.
    label: u16,
}

impl Plane {
    /// Excludes nothing.
    pub const NONE: Plane = Plane { normal: Vec3A::ZERO, offset: 0.0, label: NO_PLANE };
    pub fn new(normal: Vec3, point: Vec3) -> Plane {
        Plane { normal: normal.into(), offset: normal.dot(point), label: NO_PLANE }
    }
}

/// Nodes and leaves visited by traversals ([`Accel::nearest_counted`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Visits {
    pub nodes: u64,
    /// Leaves tested (each one or two blocks, one SIMD test on AVX2).
    pub leaves: u64,
}

/// What a traversal counts: nothing (`()`, compiled away) or [`Visits`].
trait Tally {
    fn node(&mut self);
    fn leaf(&mut self);
}

impl Tally for () {
    #[inline(always)]
    fn node(&mut self) {}
    #[inline(always)]
    fn leaf(&mut self) {}
}

impl Tally for Visits {
    #[inline(always)]
    fn node(&mut self) {
        self.nodes += 1;
    }
    #[inline(always)]
    fn leaf(&mut self) {
        self.leaves += 1;
    }
}

/// A nearest hit: the patch and the distance from the true origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub patch: u32,
    pub distance: f32,
}

/// The acceleration structure over a scene's primitives (triangles and parallelograms).
pub struct Accel {
    /// Wide nodes, the root first.
    nodes: Vec<Node>,
    /// The leaves' primitives as SIMD blocks: a leaf naming block `b` and `count` holds them
    /// in lanes `0..count` of `blocks[b..]` (four per block, so one or two blocks).
    blocks: Vec<Tri4>,
    /// How far behind its origin every ray starts.
    backoff: f32,
    /// Distance under which a parallel triangle counts as coplanar with an excluded plane.
    plane_eps: f32,
    /// How far from a triangle's plane both ends of a packet must lie for the packet to skip
    /// it ([`triangle::Tri4::apart`]): `1e-4 * scale`, some 800 times the coordinates' rounding.
    side_margin: f32,
    /// Whether single-ray box tests use AVX2 + FMA (detected at build; answers are the same).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    avx: bool,
    /// The scene's plane classes, which label flat subtrees.
    classes: PlaneClasses,
}

impl Accel {
    /// Builds the BVH over the scene's patches (each one parallelogram or a triangle fan).
    ///
    /// Panics if the tree would need a traversal stack deeper than 256 entries, which the
    /// builder's depth limit rules out (`sah::SAH_DEPTH`).
    pub fn build(scene: &Scene) -> Accel {
        let primitives = primitives(scene);
        let scale = scene.scale();
        let plane_eps = scale * crate::scene::PLANE_EPS;
        let classes = PlaneClasses::of(scene, &primitives, plane_eps);
        let mut built = build::build(&primitives, &classes.of_primitives(&primitives));
        assert!(built.max_pending <= STACK, "BVH needs a stack of {} entries, more than {STACK}", built.max_pending);
        assert!(built.nodes.iter().all(Node::inner_children_side_by_side), "inner children are not side by side");
        classes.label(&mut built.nodes, &built.blocks, plane_eps);
        Accel {
            classes,
            nodes: crate::pages::copied(&built.nodes),
            blocks: crate::pages::copied(&built.blocks),
            backoff: 2e-4 + scale * 1e-6,
            plane_eps,
            side_margin: scale * 1e-4,
            avx: use_avx(),
        }
    }

    /// The plane through `point` with unit `normal` ([`Plane::new`]), labelled for culling
    /// when it is exactly the plane of one of the scene's plane classes (`planar.rs`).
    pub fn plane(&self, normal: Vec3, point: Vec3) -> Plane {
        let plane = Plane::new(normal, point);
        Plane { label: self.classes.find(&plane), ..plane }
    }

    /// The plane the rays leaving each patch of `scene` (the scene this was built from) ignore:
    /// its plane class's, labelled for culling (`planar.rs`), or its own.
    pub fn patch_planes(&self, scene: &Scene) -> Vec<Plane> {
        let (planes, of_patch) = self.ray_planes(scene);
        of_patch.iter().map(|&index| planes[index as usize]).collect()
    }

    /// [`Accel::patch_planes`] without repeats: the distinct planes (the classes', in id order,
    /// then the own planes of patches without a class) and each patch's index among them.
    pub fn ray_planes(&self, scene: &Scene) -> (Vec<Plane>, Vec<u32>) {
        let mut planes = self.classes.planes().to_vec();
        let of_patch = (scene.patches.iter().enumerate())
            .map(|(i, patch)| match self.classes.of_patch(i) {
                Some(class) => class as u32,
                None => {
                    planes.push(Plane::new(patch.normal, patch.vertices[0]));
                    planes.len() as u32 - 1
                }
            })
            .collect();
        (planes, of_patch)
    }

    /// Whether `tri` lies in `plane` ([`excludes`]).
    #[inline(always)]
    fn excluded(&self, tri: &Tri, plane: &Plane) -> bool {
        excludes(plane, tri, self.plane_eps)
    }

    /// [`Accel::excluded`] for the four lanes of a block.
    #[inline(always)]
    fn excluded4(&self, block: &Tri4, plane: &Plane) -> u32 {
        excluded_block(block, plane, self.plane_eps)
    }

    /// The blocks of the leaf of `count` primitives starting at block `first`.
    #[inline(always)]
    fn leaf_blocks(&self, first: usize, count: usize) -> &[Tri4] {
        leaf_of(&self.blocks, first, count)
    }

    /// The ray from `backoff` behind `origin` along the unit `direction`, hits counting from
    /// `origin` on and before `max` past it.
    #[inline(always)]
    fn ray(&self, origin: Vec3, direction: Vec3, max: f32) -> Ray {
        let d = Vec3A::from(direction);
        Ray {
            origin: Vec3A::from(origin) - d * self.backoff,
            direction: d,
            tmin: self.backoff,
            tmax: self.backoff + max,
        }
    }

    /// The ray of the open segment `from -> to`, or None when it has no length.
    #[inline(always)]
    fn segment(&self, from: Vec3, to: Vec3) -> Option<Ray> {
        let delta = to - from;
        let length = delta.length();
        (length > 0.0).then(|| self.ray(from, delta / length, length))
    }

    /// The nearest patch hit along the unit `direction`, ignoring triangles in `skip`'s plane.
    #[inline]
    pub fn nearest(&self, origin: Vec3, direction: Vec3, skip: &Plane) -> Option<Hit> {
        self.nearest_tallied(origin, direction, skip, &mut ())
    }

    /// [`Accel::nearest`], adding the nodes and leaves it visits to `visits` (for
    /// benchmarks: how good a tree is, free of timing noise).
    pub fn nearest_counted(&self, origin: Vec3, direction: Vec3, skip: &Plane, visits: &mut Visits) -> Option<Hit> {
        self.nearest_tallied(origin, direction, skip, visits)
    }

    #[inline(always)]
    fn nearest_tallied<T: Tally>(&self, origin: Vec3, direction: Vec3, skip: &Plane, tally: &mut T) -> Option<Hit> {
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: `avx` is set only where the CPU has AVX2 and FMA (`Accel::build`).
            return unsafe { self.nearest_avx(origin, direction, skip, tally) };
        }
        self.nearest_with::<BoxRay, SseLeaf, T>(origin, direction, skip, tally)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline] // into `Renderer::walk_avx`
    unsafe fn nearest_avx<T: Tally>(&self, origin: Vec3, direction: Vec3, skip: &Plane, tally: &mut T) -> Option<Hit> {
        self.nearest_with::<node::AvxRay, leaf::AvxLeaf, T>(origin, direction, skip, tally)
    }

    /// [`Accel::nearest`]'s AVX2 traversal, inlined into its caller.
    ///
    /// # Safety
    /// Only from a function compiled with `#[target_feature(enable = "avx2,fma")]` (and so only
    /// where the CPU has them): the traversal's vector code is compiled as part of it.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    pub(crate) unsafe fn nearest_inlined_avx(&self, origin: Vec3, direction: Vec3, skip: &Plane) -> Option<Hit> {
        self.nearest_with::<node::AvxRay, leaf::AvxLeaf, ()>(origin, direction, skip, &mut ())
    }

    #[inline(always)]
    fn nearest_with<B: BoxTest, L: LeafTest, T: Tally>(
        &self,
        origin: Vec3,
        direction: Vec3,
        skip: &Plane,
        tally: &mut T,
    ) -> Option<Hit> {
        let ray = self.ray(origin, direction, f32::INFINITY);
        let boxes = B::new(ray.origin, ray.direction, ray.tmin);
        let leaf = L::new(&ray);
        // The least (t, patch) so far.
        let (mut best_t, mut best_patch) = (f32::INFINITY, u32::MAX);
        let mut stack = Stack::<(u32, f32)>::new();
        let mut node = 0usize;
        loop {
            let current = &self.nodes[node];
            tally.node();
            let (mask, near) = boxes.hit(current, best_t);
            let mask = mask & !current.in_plane(skip.label);
            // Leaves first: their hits shorten the ray before the inner children are ordered.
            let mut leaves = mask & current.leaves;
            while leaves != 0 {
                let slot = leaves.trailing_zeros() as usize;
                leaves &= leaves - 1;
                let Ok((first, count)) = current.children[slot].decode() else { unreachable!("slot {slot} is a leaf") };
                let blocks = self.leaf_blocks(first, count);
                tally.leaf();
                let (ts, mut lanes) = leaf.hits(blocks, best_t);
                if lanes != 0 {
                    lanes &= !L::excluded(blocks, skip, self.plane_eps);
                }
                while lanes != 0 {
                    let lane = lanes.trailing_zeros() as usize;
                    lanes &= lanes - 1;
                    let (t, patch) = (ts[lane], blocks[lane / 4].patch[lane % 4]);
                    if t < best_t || (t == best_t && patch < best_patch) {
                        (best_t, best_patch) = (t, patch);
                    }
                }
            }
            // Inner children: the nearest next, the others onto the stack, farthest deepest. The
            // nearest is carried in registers, not through the stack: most visits enter one inner
            // child, and the way from a node to the next is the traversal's critical chain.
            let mut inner = mask & !current.leaves;
            let limit = best_t * (1.0 + MARGIN);
            if inner != 0 {
                let mut nearest = take_inner(current, &mut inner, &near);
                if inner != 0 {
                    let mut farther = [(0u32, 0f32); WIDTH];
                    let mut count = 0;
                    while inner != 0 {
                        let candidate = take_inner(current, &mut inner, &near);
                        // Written as two selects on purpose: this form compiles to branch-free moves,
                        // while a pair swap or one shared `closer` test compiled to branches
                        // (simulated mispredicts 7.7 -> 8.3 and 9.2 per ray, walk rays slower).
                        let keep = if candidate.1 < nearest.1 { candidate } else { nearest };
                        farther[count] = if candidate.1 < nearest.1 { nearest } else { candidate };
                        nearest = keep;
                        count += 1;
                    }
                    sort_far_to_near(&mut farther[..count]);
                    for &pair in &farther[..count] {
                        stack.push(pair);
                    }
                }
                if nearest.1 <= limit {
                    node = nearest.0 as usize;
                    continue;
                }
            }
            loop {
                let Some((next, entry)) = stack.pop() else {
                    return (best_patch != u32::MAX)
                        .then(|| Hit { patch: best_patch, distance: best_t - self.backoff });
                };
                if entry <= limit {
                    node = next as usize;
                    break;
                }
            }
        }
    }

    /// Whether anything blocks the open segment `from -> to`, ignoring triangles in either
    /// end's plane. Any-hit: stops at the first blocker.
    #[inline]
    pub fn occluded(&self, from: Vec3, from_plane: &Plane, to: Vec3, to_plane: &Plane) -> bool {
        self.segment(from, to).is_some_and(|ray| self.occluded_ray(&ray, from_plane, to_plane))
    }

    /// Whether a triangle not in either plane blocks `ray` within `[tmin, tmax)`.
    #[inline(always)]
    fn occluded_ray(&self, ray: &Ray, from_plane: &Plane, to_plane: &Plane) -> bool {
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: as in `nearest`.
            return unsafe { self.occluded_avx(ray, from_plane, to_plane) };
        }
        self.occluded_with::<BoxRay, SseLeaf>(ray, from_plane, to_plane)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn occluded_avx(&self, ray: &Ray, from_plane: &Plane, to_plane: &Plane) -> bool {
        self.occluded_with::<node::AvxRay, leaf::AvxLeaf>(ray, from_plane, to_plane)
    }

    #[inline(always)]
    fn occluded_with<B: BoxTest, L: LeafTest>(&self, ray: &Ray, from_plane: &Plane, to_plane: &Plane) -> bool {
        let boxes = B::new(ray.origin, ray.direction, ray.tmin);
        let leaf = L::new(ray);
        self.traverse_any(
            |node| boxes.hit(node, ray.tmax).0 & !(node.in_plane(from_plane.label) | node.in_plane(to_plane.label)),
            |first, count| {
                let blocks = self.leaf_blocks(first, count);
                let (_, hits) = leaf.hits(blocks, f32::INFINITY);
                hits != 0
                    && hits
                        & !L::excluded(blocks, from_plane, self.plane_eps)
                        & !L::excluded(blocks, to_plane, self.plane_eps)
                        != 0
            },
        )
    }

    /// Depth-first traversal for any-hit queries: enters the children `enter(node)` selects,
    /// calls `leaf(first block, primitive count)` on each leaf, and stops as soon as `leaf` returns
    /// true. Returns whether it stopped.
    #[inline(always)]
    fn traverse_any(&self, mut enter: impl FnMut(&Node) -> u32, mut leaf: impl FnMut(usize, usize) -> bool) -> bool {
        let mut stack = Stack::<u32>::new();
        let mut node = 0usize;
        loop {
            let mut bits = enter(&self.nodes[node]);
            while bits != 0 {
                let slot = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                match self.nodes[node].children[slot].decode() {
                    Ok((block, count)) => {
                        if leaf(block, count) {
                            return true;
                        }
                    }
                    Err(child) => stack.push(child as u32),
                }
            }
            match stack.pop() {
                Some(next) => node = next as usize,
                None => return false,
            }
        }
    }

    /// Wide nodes of the tree.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Primitives (triangles and parallelograms) in the leaves.
    pub fn primitive_count(&self) -> usize {
        self.blocks.iter().flat_map(|b| b.patch).filter(|&p| p != u32::MAX).count()
    }
}

/// The paper room turned 20 degrees about the axis `(1, 1, 1)` through its centre: no wall is
/// axis-aligned, so no cell of a split face is an exact grid cell (for tests of plane handling
/// in general position).
#[cfg(test)]
pub(crate) fn tilted_room() -> Scene {
    let axis = glam::DVec3::ONE.normalize();
    let turn = glam::DQuat::from_axis_angle(axis, 20f64.to_radians());
    let centre = glam::DVec3::new(3.0, 1.5, 2.5);
    moved_room(|p| turn * (p - centre) + centre)
}

/// The paper room with every vertex moved by `place`.
#[cfg(test)]
pub(crate) fn moved_room(place: impl Fn(glam::DVec3) -> glam::DVec3) -> Scene {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/paper/job.toml");
    let mut bundle = crate::bundle::Bundle::load(&path).unwrap();
    let obj = bundle.files.get_mut("room.obj").expect("the paper room's OBJ");
    *obj = obj
        .lines()
        .map(|line| match line.strip_prefix("v ") {
            Some(rest) => {
                let v: Vec<f64> = rest.split_whitespace().map(|x| x.parse().unwrap()).collect();
                let p = place(glam::DVec3::new(v[0], v[1], v[2]));
                format!("v {:.9} {:.9} {:.9}\n", p.x, p.y, p.z)
            }
            None => format!("{line}\n"),
        })
        .collect();
    bundle.scene(&bundle.job().unwrap()).unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::Bundle;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn unit(rng: &mut Xoshiro256PlusPlus) -> f32 {
        (rng.next_u32() >> 8) as f32 / (1u32 << 24) as f32
    }

    /// The least `(t, patch)` over every triangle of the scene, without the BVH.
    fn brute_nearest(accel: &Accel, tris: &[Tri], origin: Vec3, direction: Vec3, skip: &Plane) -> Option<Hit> {
        let ray = accel.ray(origin, direction, f32::INFINITY);
        let best = tris
            .iter()
            .map(|tri| (tri.intersect(&ray), tri))
            .filter(|(t, tri)| *t < f32::INFINITY && !accel.excluded(tri, skip))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.patch.cmp(&b.1.patch)));
        best.map(|(t, tri)| Hit { patch: tri.patch, distance: t - accel.backoff })
    }

    fn brute_occluded(accel: &Accel, tris: &[Tri], from: Vec3, from_plane: &Plane, to: Vec3, to_plane: &Plane) -> bool {
        let Some(ray) = accel.segment(from, to) else { return false };
        tris.iter().any(|tri| {
            tri.intersect(&ray) < f32::INFINITY && !accel.excluded(tri, from_plane) && !accel.excluded(tri, to_plane)
        })
    }

    /// A direction about `normal`: mostly cosine-like, one in four grazing the surface.
    fn direction(rng: &mut Xoshiro256PlusPlus, normal: Vec3) -> Vec3 {
        let (tangent, bitangent) = normal.any_orthonormal_pair();
        let phi = unit(rng) * std::f32::consts::TAU;
        let up = if rng.next_u32() % 4 == 0 { unit(rng) * 1e-3 } else { unit(rng).sqrt() };
        let side = (1.0 - up * up).max(0.0).sqrt();
        (normal * up + tangent * side * phi.cos() + bitangent * side * phi.sin()).normalize()
    }

    fn check_scene(scene: &Scene, rays: usize, seed: u64) {
        let mut accel = Accel::build(scene);
        for avx in [false, crate::simd::avx_or_report_skip("queries_match_brute_force (AVX2 traversal)")] {
            accel.avx = avx;
            check_accel(&accel, scene, rays, seed);
        }
    }

    fn check_accel(accel: &Accel, scene: &Scene, rays: usize, seed: u64) {
        let tris = primitives(scene);
        assert_eq!(accel.primitive_count(), tris.len(), "the BVH holds every primitive once");
        // The patches' planes as rendering uses them, so that flat subtrees are culled too.
        let planes = accel.patch_planes(scene);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let (mut hits, mut blocked_count) = (0, 0);
        let mut scratch = packet::PacketScratch::default();
        let mut blocked = Vec::new();
        for _ in 0..rays {
            let index = rng.next_u32() as usize % scene.patches.len();
            let patch = &scene.patches[index];
            let origin = patch.uniform_point(unit(&mut rng), unit(&mut rng), unit(&mut rng));
            let side = if rng.next_u32() % 2 == 0 { patch.normal } else { -patch.normal };
            let d = direction(&mut rng, side);
            let found = accel.nearest(origin, d, &planes[index]);
            assert_eq!(
                found,
                brute_nearest(accel, &tris, origin, d, &planes[index]),
                "nearest from {origin} along {d}"
            );
            hits += found.is_some() as u32;
            // Segments to a cluster of nearby points (like a path vertex's shadow rays), some
            // ending on a surface, traced one by one and as packets.
            let centre = origin + d * unit(&mut rng) * scene.scale();
            let targets: Vec<ShadowTarget> = (0..13)
                .map(|k| {
                    let jitter = Vec3::new(unit(&mut rng), unit(&mut rng), unit(&mut rng)) - 0.5;
                    let point = if k == 0 { found.map_or(centre, |h| origin + d * h.distance) } else { centre };
                    ShadowTarget { point: point + jitter * 0.05 * k as f32, plane: 0 }
                })
                .collect();
            accel.occluded_many(origin, &planes[index], &[Plane::NONE], &targets, &mut blocked, &mut scratch);
            for (target, &packet_answer) in targets.iter().zip(&blocked) {
                let single = accel.occluded(origin, &planes[index], target.point, &Plane::NONE);
                let brute = brute_occluded(accel, &tris, origin, &planes[index], target.point, &Plane::NONE);
                assert_eq!(single, brute, "occluded from {origin} to {}", target.point);
                assert_eq!(packet_answer, brute, "packet occluded from {origin} to {}", target.point);
                blocked_count += brute as u32;
            }
        }
        let segments = rays as u32 * 13;
        assert!(hits > rays as u32 / 4, "only {hits} of {rays} rays hit: the test rays are not meaningful");
        assert!(
            blocked_count > segments / 10 && blocked_count < segments * 9 / 10,
            "{blocked_count} of {segments} segments blocked: the test segments are not meaningful"
        );
    }

    #[test]
    fn queries_match_brute_force_cornell() {
        let bundle = Bundle::embedded();
        let scene = bundle.scene(&bundle.job().unwrap()).unwrap();
        check_scene(&scene, 3000, 11);
    }

    #[test]
    fn queries_match_brute_force_paper_room() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/paper/job.toml");
        let bundle = Bundle::load(&path).unwrap();
        let scene = bundle.scene(&bundle.job().unwrap()).unwrap();
        check_scene(&scene, 1500, 12);
    }

    #[test]
    fn queries_match_brute_force_tilted_room() {
        check_scene(&tilted_room(), 1500, 13);
    }

    /// Rays along the axes (direction components exactly 0, so 1/d is infinite) from patch
    /// corners and edge midpoints, which lie exactly on the planes of the boxes around them:
    /// the slab tests must keep every box such a ray grazes (`AvxRay::new`'s NaN slabs), and
    /// answers must equal the brute force's, on either box test.
    #[test]
    fn axis_parallel_rays_match_brute_force() {
        // Centred on the origin, so that boxes straddle the coordinate planes and ray origins
        // have either sign (where 0 * inf and inf - inf differ from plane to plane).
        let scene = moved_room(|p| p - glam::DVec3::new(3.0, 1.5, 2.5));
        let mut accel = Accel::build(&scene);
        let tris = primitives(&scene);
        let planes = accel.patch_planes(&scene);
        let axes = [Vec3::X, Vec3::Y, Vec3::Z, -Vec3::X, -Vec3::Y, -Vec3::Z];
        let mut hits = 0;
        for avx in [false, crate::simd::avx_or_report_skip("axis_parallel_rays_match_brute_force (AVX2 traversal)")] {
            accel.avx = avx;
            for (index, patch) in scene.patches.iter().enumerate().step_by(7) {
                let [a, b] = [patch.vertices[0], patch.vertices[1]];
                for (k, origin) in [a, (a + b) * 0.5].into_iter().enumerate() {
                    let d = axes[(index + k) % axes.len()];
                    let found = accel.nearest(origin, d, &planes[index]);
                    assert_eq!(
                        found,
                        brute_nearest(&accel, &tris, origin, d, &planes[index]),
                        "from {origin} along {d}"
                    );
                    hits += found.is_some() as u32;
                    let to = origin + d * 2.0;
                    assert_eq!(
                        accel.occluded(origin, &planes[index], to, &Plane::NONE),
                        brute_occluded(&accel, &tris, origin, &planes[index], to, &Plane::NONE),
                        "segment from {origin} to {to}"
                    );
                }
            }
        }
        assert!(hits > 1000, "only {hits} axis-parallel rays hit: the test rays are not meaningful");
    }

    #[test]
    fn tiny_scenes() {
        // One patch: the root is a leaf. A ray hits it from either side, never from within.
        let bundle = Bundle::embedded();
        let mut scene = bundle.scene(&bundle.job().unwrap()).unwrap();
        scene.patches.truncate(1);
        let scene = Scene::from_patches(scene.patches);
        let accel = Accel::build(&scene);
        let patch = &scene.patches[0];
        let centre = patch.uniform_point(0.3, 0.3, 0.3);
        let above = centre + patch.normal;
        let hit = accel.nearest(above, -patch.normal, &Plane::NONE).expect("straight down onto the patch");
        assert_eq!(hit.patch, 0);
        assert!((hit.distance - 1.0).abs() < 1e-5, "{hit:?}");
        assert!(accel.nearest(above, patch.normal, &Plane::NONE).is_none());
        assert!(accel.occluded(above, &Plane::NONE, centre - patch.normal, &Plane::NONE));
        // No patches at all: nothing is ever hit.
        let empty = Accel::build(&Scene::from_patches(Vec::new()));
        assert!(empty.nearest(Vec3::ZERO, Vec3::X, &Plane::NONE).is_none());
        assert!(!empty.occluded(Vec3::ZERO, &Plane::NONE, Vec3::X, &Plane::NONE));
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use crate::bundle::Bundle;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Not a test: `cargo test --release -p relight-worker --lib speed -- --ignored --nocapture`;
    /// `SCENE=cornell` (a folder of `scenes/`) or `SCENE=/path/to/job.toml` picks the scene.
    #[test]
    #[ignore]
    fn rays_per_second() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(std::env::var("SCENE").map_or(
            "../../scenes/paper/job.toml".into(),
            |s| if s.starts_with('/') { s } else { format!("../../scenes/{s}/job.toml") },
        ));
        let bundle = Bundle::load(&path).unwrap();
        let scene = bundle.scene(&bundle.job().unwrap()).unwrap();
        let t0 = std::time::Instant::now();
        let accel = Accel::build(&scene);
        eprintln!("build {:?}, {} nodes, {} primitives", t0.elapsed(), accel.nodes.len(), accel.primitive_count());
        let planes: Vec<Plane> = scene.patches.iter().map(|p| Plane::new(p.normal, p.vertices[0])).collect();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let u = |r: &mut Xoshiro256PlusPlus| (r.next_u32() >> 8) as f32 / (1u32 << 24) as f32;
        let rays: Vec<(Vec3, Vec3, usize)> = (0..1_000_000)
            .map(|_| {
                let index = rng.next_u32() as usize % scene.patches.len();
                let patch = &scene.patches[index];
                let o = patch.uniform_point(u(&mut rng), u(&mut rng), u(&mut rng));
                let (t, b) = patch.normal.any_orthonormal_pair();
                let phi = u(&mut rng) * std::f32::consts::TAU;
                let up = u(&mut rng).sqrt();
                let side = (1.0 - up * up).sqrt();
                (o, (patch.normal * up + t * side * phi.cos() + b * side * phi.sin()).normalize(), index)
            })
            .collect();
        for _ in 0..3 {
            let t0 = std::time::Instant::now();
            let mut hits = 0u64;
            for &(o, d, i) in &rays {
                hits += accel.nearest(o, d, &planes[i]).map_or(0, |h| h.patch as u64);
            }
            let nearest = rays.len() as f64 / t0.elapsed().as_secs_f64();
            let mut visits = Visits::default();
            for &(o, d, i) in &rays {
                accel.nearest_counted(o, d, &planes[i], &mut visits);
            }
            let per_ray = |count: u64| count as f64 / rays.len() as f64;
            eprintln!("per nearest ray: {:.2} nodes, {:.2} leaves", per_ray(visits.nodes), per_ray(visits.leaves));
            let t0 = std::time::Instant::now();
            let mut blocked = 0u64;
            let light = Vec3::new(2.9, 2.99, 2.5);
            for &(o, _, i) in &rays {
                blocked += accel.occluded(o, &planes[i], light, &Plane::NONE) as u64;
            }
            let occlusion = rays.len() as f64 / t0.elapsed().as_secs_f64();
            eprintln!("nearest {:.2} M/s, occlusion {:.2} M/s ({hits} {blocked})", nearest / 1e6, occlusion / 1e6);
        }
    }
}
