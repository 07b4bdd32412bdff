//! Building the wide BVH: obvhs builds a binary tree (PLOC, reinsertion optimisation, leaf
//! collapse by SAH cost), and we collapse it into [`Node`]s, opening the largest child box
//! first, with each leaf's primitives stored as one SIMD block.

use super::node::{Child, Node, WIDTH};
use super::triangle::{Tri, Tri4, BARY_EPS};
use glam::Vec3A;
use obvhs::aabb::Aabb;
use obvhs::bvh2::builder::build_bvh2;
use obvhs::bvh2::Bvh2;
use obvhs::BvhBuildParams;
use std::time::Duration;

/// Triangles per leaf the binary builder may collapse into one: one [`Tri4`].
const LEAF_SIZE: u32 = 4;

/// The nodes (root first) and the leaves' primitives.
pub struct Built {
    pub nodes: Vec<Node>,
    /// The leaves' primitives as SIMD blocks (at most four each, unused lanes degenerate).
    pub blocks: Vec<Tri4>,
    /// The most children a traversal ever has pending: a bound on its stack.
    pub max_pending: usize,
}

pub fn build(tris: &[Tri]) -> Built {
    if tris.is_empty() {
        return Built { nodes: vec![Node::empty()], blocks: Vec::new(), max_pending: 0 };
    }
    // medium_build() with search_depth_threshold = 0: the default 3 builds a poor tree on
    // grid-like scenes (DEVELOPERS.md).
    let mut params = BvhBuildParams::medium_build();
    params.search_depth_threshold = 0;
    params.max_prims_per_leaf = LEAF_SIZE;
    let boxes = padded_boxes(tris);
    let bvh2 = build_bvh2(&boxes, params, &mut Duration::default());
    let mut out = Built { nodes: Vec::new(), blocks: Vec::new(), max_pending: 0 };
    collapse(&bvh2, 0, tris, &mut out, 0);
    out
}

/// Emits the wide node for binary node `index` and, recursively, its subtree; returns its
/// position. `pending` counts the siblings left on a traversal stack above it.
fn collapse(bvh2: &Bvh2, index: usize, tris: &[Tri], out: &mut Built, pending: usize) -> u32 {
    let position = out.nodes.len();
    out.nodes.push(Node::empty());
    let slots = open_children(bvh2, index);
    out.max_pending = out.max_pending.max(pending + slots.len());
    let mut node = Node::empty();
    for (slot, &child) in slots.iter().enumerate() {
        let binary = &bvh2.nodes[child];
        let encoded = if binary.prim_count > 0 {
            assert!(binary.prim_count <= LEAF_SIZE, "a leaf of {} primitives", binary.prim_count);
            let block = out.blocks.len() as u32;
            let range = binary.first_index as usize..(binary.first_index + binary.prim_count) as usize;
            let leaf: Vec<Tri> = bvh2.primitive_indices[range].iter().map(|&i| tris[i as usize]).collect();
            out.blocks.push(Tri4::new(&leaf));
            Child::leaf(block, binary.prim_count)
        } else {
            Child::inner(collapse(bvh2, child, tris, out, pending + slots.len() - 1))
        };
        node.set(slot, binary.aabb.min, binary.aabb.max, encoded);
    }
    out.nodes[position] = node;
    position as u32
}

/// Up to [`WIDTH`] binary nodes whose boxes together cover binary node `index`: its children, with
/// the inner child of largest surface area replaced by its own two children while room is left.
/// A root that is itself a leaf is its own single slot.
fn open_children(bvh2: &Bvh2, index: usize) -> Vec<usize> {
    let node = &bvh2.nodes[index];
    if node.prim_count > 0 {
        return vec![index];
    }
    let first = node.first_index as usize;
    let mut slots = vec![first, first + 1];
    while slots.len() < WIDTH {
        let largest = slots
            .iter()
            .enumerate()
            .filter(|&(_, &c)| bvh2.nodes[c].prim_count == 0)
            .max_by(|a, b| area(bvh2, *a.1).total_cmp(&area(bvh2, *b.1)))
            .map(|(i, _)| i);
        let Some(i) = largest else { break };
        let opened = bvh2.nodes[slots[i]].first_index as usize;
        slots.splice(i..=i, [opened, opened + 1]);
    }
    slots
}

fn area(bvh2: &Bvh2, index: usize) -> f32 {
    let d: Vec3A = bvh2.nodes[index].aabb.max - bvh2.nodes[index].aabb.min;
    d.x * d.y + d.y * d.z + d.z * d.x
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
            let mut aabb = Aabb::INVALID;
            for corner in tri.corners() {
                aabb.extend(corner);
            }
            let pad = 2.0 * BARY_EPS * (tri.e1.length() + tri.e2.length()) + rounding;
            Aabb { min: aabb.min - pad, max: aabb.max + pad }
        })
        .collect()
}
