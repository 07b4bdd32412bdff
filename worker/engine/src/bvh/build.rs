//! Building the wide BVH: the binned-SAH splitter ([`super::sah`]) cuts each node's primitives
//! into up to [`WIDTH`] children, and we emit them as [`Node`]s, each node's inner children side
//! by side in its first slots (so a traversal computes a child's index instead of loading it),
//! each leaf's primitives stored as one or two consecutive SIMD blocks. (Why our own build and
//! not a library's tree: `docs/engine-notes.md#own-bvh`.)

use super::node::{Child, Node, WIDTH};
use super::sah::{self, Aabb, Item, Set};
use super::triangle::{Tri, Tri4, BARY_EPS};
use rayon::prelude::*;

/// The nodes (root first) and the leaves' primitives.
pub struct Built {
    pub nodes: Vec<Node>,
    /// The leaves' primitives as SIMD blocks (four each, unused lanes degenerate); a leaf of
    /// more than four primitives fills two consecutive blocks.
    pub blocks: Vec<Tri4>,
    /// The most children a traversal ever has pending: a bound on its stack.
    pub max_pending: usize,
}

/// Sets of at least this many primitives build their inner children's subtrees in parallel.
const PARALLEL_SET: usize = 1 << 14;

/// The tree over `tris`, given each one's plane class (`planar.rs`; [`sah::MIXED`] for none),
/// which the builder uses to keep walls in subtrees of their own ([`sah`]).
pub fn build(tris: &[Tri], classes: &[u32]) -> Built {
    build_with(tris, classes, PARALLEL_SET)
}

/// [`build`], building in parallel below sets of at least `parallel_from` primitives. The tree
/// is the same however it is built: subtrees are spliced in slot order, depth first, exactly
/// where a sequential build emits them (`tests::parallel_builds_equal_sequential_ones`).
fn build_with(tris: &[Tri], classes: &[u32], parallel_from: usize) -> Built {
    assert_eq!(tris.len(), classes.len(), "one plane class per primitive");
    if tris.is_empty() {
        return Built { nodes: vec![Node::empty()], blocks: Vec::new(), max_pending: 0 };
    }
    let mut items: Vec<Item> = (padded_boxes(tris).into_iter().zip(tris).zip(classes).enumerate())
        .map(|(i, ((bounds, tri), &class))| Item { bounds, index: i as u32, area: tri.area(), class })
        .collect();
    let set = Set::new(&items, 0..items.len());
    subtree(&mut items, set, tris, Level { depth: 0, pending: 0, parallel_from })
}

/// Where a subtree starts: its depth, the siblings a traversal has pending above it, and the
/// set size from which to build in parallel.
#[derive(Clone, Copy)]
struct Level {
    depth: usize,
    pending: usize,
    parallel_from: usize,
}

/// The subtree over `items`, which `set` describes (its range all of `items`): its node first,
/// then each child's leaf blocks or subtree in slot order, with node and block indices local to
/// it. A set small enough for one leaf becomes a node with that single leaf (only ever the root).
fn subtree(items: &mut [Item], set: Set, tris: &[Tri], level: Level) -> Built {
    let size = items.len();
    assert_eq!(set.range, 0..size, "a subtree's set spans its items");
    let children = if set.is_leaf() { vec![set] } else { sah::split_node(items, set, WIDTH, level.depth) };
    let below = Level { depth: level.depth + 1, pending: level.pending + children.len() - 1, ..level };
    // Each child's items: the children partition the range in order.
    let mut parts: Vec<&mut [Item]> = Vec::with_capacity(children.len());
    let mut rest = items;
    for child in &children {
        let (part, tail) = std::mem::take(&mut rest).split_at_mut(child.len());
        parts.push(part);
        rest = tail;
    }
    let leaves: Vec<Option<Vec<Tri4>>> =
        children.iter().zip(&parts).map(|(child, part)| child.is_leaf().then(|| leaf_blocks(part, tris))).collect();
    // Each inner child's set, its range made local to its part.
    let inner: Vec<(&mut [Item], Set)> = children
        .iter()
        .zip(parts)
        .filter(|(child, _)| !child.is_leaf())
        .map(|(child, part)| (part, Set { range: 0..child.len(), ..child.clone() }))
        .collect();
    let build = |(part, set): (&mut [Item], Set)| subtree(part, set, tris, below);
    let subtrees: Vec<Built> = if size >= level.parallel_from {
        inner.into_par_iter().map(build).collect()
    } else {
        inner.into_iter().map(build).collect()
    };
    // The layout: this node, its inner children's roots side by side (slots 0.., so that a
    // traversal finds child `s` at `first + s` with no load on its way from node to node), then
    // the rest of each inner child's subtree in slot order; the leaves take the last slots.
    let max_pending = level.pending + children.len();
    let inner_count = subtrees.len();
    let mut out = Built { nodes: vec![Node::empty(); 1 + inner_count], blocks: Vec::new(), max_pending };
    let mut node = Node::empty();
    let inner_bounds = children.iter().filter(|child| !child.is_leaf()).map(|child| child.bounds);
    for (slot, (sub, bounds)) in subtrees.into_iter().zip(inner_bounds).enumerate() {
        let root = 1 + slot as u32;
        out.splice(sub, root);
        node.set(slot, bounds.min, bounds.max, Child::inner(root));
    }
    let leaf_children = children.iter().zip(leaves).filter_map(|(child, blocks)| Some((child, blocks?)));
    for (slot, (child, blocks)) in (inner_count..).zip(leaf_children) {
        let first = out.blocks.len() as u32;
        out.blocks.extend(blocks);
        node.set(slot, child.bounds.min, child.bounds.max, Child::leaf(first, child.len() as u32));
    }
    out.nodes[0] = node;
    out
}

impl Built {
    /// Takes in a subtree built on its own: its root at `root` (a place already reserved), its
    /// other nodes appended, and its blocks appended, every index in it moved accordingly.
    fn splice(&mut self, sub: Built, root: u32) {
        let (rest, blocks) = (self.nodes.len() as u32, self.blocks.len() as u32);
        // The subtree's node 0 is its root, which no node of it names; the others move as one.
        let place = |index: u32| if index == 0 { root } else { rest + index - 1 };
        for (index, mut node) in sub.nodes.into_iter().enumerate() {
            node.relocate(place, blocks);
            if index == 0 {
                self.nodes[root as usize] = node;
            } else {
                self.nodes.push(node);
            }
        }
        self.blocks.extend(sub.blocks);
        self.max_pending = self.max_pending.max(sub.max_pending);
    }
}

/// A leaf's primitives as one or two blocks.
fn leaf_blocks(items: &[Item], tris: &[Tri]) -> Vec<Tri4> {
    let prims: Vec<Tri> = items.iter().map(|item| tris[item.index as usize]).collect();
    prims.chunks(4).map(Tri4::new).collect()
}

/// Each primitive's bounds, grown so that a box test never culls a hit the triangle test
/// reports: by the barycentric tolerance (hits up to `BARY_EPS` of each edge outside the
/// primitive count), and by four units of rounding of the scene's largest coordinate (slab
/// distances `(bound - origin) / d` round at that scale; a ray grazing a wall meets the edges
/// of the patches standing on it exactly at their bounds).
fn padded_boxes(tris: &[Tri]) -> Vec<Aabb> {
    let largest = tris.iter().flat_map(|t| t.corners()).map(|c| c.abs().max_element()).fold(0.0f32, f32::max);
    let rounding = 4.0 * f32::EPSILON * largest;
    tris.iter()
        .map(|tri| {
            let bounds = tri.corners().fold(Aabb::EMPTY, |b, c| Aabb { min: b.min.min(c), max: b.max.max(c) });
            let pad = 2.0 * BARY_EPS * (tri.e1.length() + tri.e2.length()) + rounding;
            Aabb { min: bounds.min - pad, max: bounds.max + pad }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::Bundle;

    #[test]
    fn parallel_builds_equal_sequential_ones() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/paper/job.toml");
        let bundle = Bundle::load(&path).unwrap();
        let scene = bundle.scene(&bundle.job().unwrap()).unwrap();
        let tris = super::super::primitives(&scene);
        let eps = scene.scale() * crate::scene::PLANE_EPS;
        let classes = super::super::planar::PlaneClasses::of(&scene, &tris, eps).of_primitives(&tris);
        let (sequential, parallel) = (build_with(&tris, &classes, usize::MAX), build_with(&tris, &classes, 1));
        assert!(sequential.nodes.len() > 100);
        assert!(sequential.nodes == parallel.nodes && sequential.blocks == parallel.blocks);
        assert_eq!(sequential.max_pending, parallel.max_pending);
    }
}
