//! Building the wide BVH: the binned-SAH splitter ([`super::sah`]) cuts each node's primitives
//! into up to [`WIDTH`] children, and we emit them depth first as [`Node`]s, each leaf's
//! primitives stored as one or two consecutive SIMD blocks.
//!
//! This replaced a collapse of obvhs's binary PLOC tree, whose 8-wide nodes a walk ray visited
//! 12 to 17 % more often (8.03 against 7.15 nodes per ray on the paper scene, 10.74 against
//! 9.20 at 107,219 patches; `docs/performance.md`).

use super::node::{Child, Node, WIDTH};
use super::sah::{self, Aabb, Item, Set};
use super::triangle::{Tri, Tri4, BARY_EPS};

/// The nodes (root first) and the leaves' primitives.
pub struct Built {
    pub nodes: Vec<Node>,
    /// The leaves' primitives as SIMD blocks (four each, unused lanes degenerate); a leaf of
    /// more than four primitives fills two consecutive blocks.
    pub blocks: Vec<Tri4>,
    /// The most children a traversal ever has pending: a bound on its stack.
    pub max_pending: usize,
}

pub fn build(tris: &[Tri]) -> Built {
    let mut out = Built { nodes: Vec::new(), blocks: Vec::new(), max_pending: 0 };
    if tris.is_empty() {
        out.nodes.push(Node::empty());
        return out;
    }
    let mut items: Vec<Item> =
        padded_boxes(tris).into_iter().enumerate().map(|(i, bounds)| Item { bounds, index: i as u32 }).collect();
    let root = Set::new(&items, 0..items.len());
    emit(&mut items, root, tris, &mut out, 0, 0);
    out
}

/// Emits the node over `set` at `depth` and, recursively, its subtree; returns its position.
/// `pending` counts the siblings left on a traversal stack above it. A root set small enough
/// for one leaf becomes a node with that single leaf.
fn emit(items: &mut [Item], set: Set, tris: &[Tri], out: &mut Built, depth: usize, pending: usize) -> u32 {
    let position = out.nodes.len();
    out.nodes.push(Node::empty());
    let children = if set.is_leaf() { vec![set] } else { sah::split_node(items, set, WIDTH, depth) };
    out.max_pending = out.max_pending.max(pending + children.len());
    let mut node = Node::empty();
    for (slot, child) in children.iter().enumerate() {
        let encoded = if child.is_leaf() {
            leaf(items, child, tris, out)
        } else {
            Child::inner(emit(items, child.clone(), tris, out, depth + 1, pending + children.len() - 1))
        };
        node.set(slot, child.bounds.min, child.bounds.max, encoded);
    }
    out.nodes[position] = node;
    position as u32
}

/// Stores a leaf set's primitives as one block.
fn leaf(items: &[Item], set: &Set, tris: &[Tri], out: &mut Built) -> Child {
    let prims: Vec<Tri> = items[set.range.clone()].iter().map(|item| tris[item.index as usize]).collect();
    let block = out.blocks.len() as u32;
    out.blocks.extend(prims.chunks(4).map(Tri4::new));
    Child::leaf(block, prims.len() as u32)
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
