//! Flat subtrees: a node slot whose every primitive lies exactly in one axis plane carries that
//! plane's id ([`Node::planes`]), and a ray that ignores the plane — the wall a walk or shadow
//! ray leaves, a [`super::Plane`] made by [`super::Accel::plane`] — culls the slot without testing it.
//! Rooms are built of axis-aligned walls, and a ray leaving one used to enter the wall's own
//! subtree first (it starts inside the wall's boxes) and test leaves whose every hit the plane
//! exclusion then dropped: a fifth of all leaf tests on the paper scene.
//!
//! The cull changes no answer. A primitive is labelled with the plane `x_a = c` only when its
//! normal is exactly `±e_a` up to rounding of the length (both other components `0.0`,
//! `|n_a| > AXIAL`) and its `v0` has `v0_a = c`; a plane gets the id only when its normal has the
//! same form and the point it was made from has coordinate `c`. Then `Accel::excluded`'s two
//! tests hold for every such primitive, as computed in f32: `|n_tri . n_plane| = |n_tri,a n_a| >
//! AXIAL^2 > PARALLEL` (the other products are zeros), and `n_plane . v0 - offset =
//! fl(n_a c) - fl(n_a c) = 0 < plane_eps` (`offset = n . point` rounds the same single product).
//! So the primitives of a culled slot are all excluded anyway, and answers, which are the least
//! `(t, patch)` or the any-hit over the primitives not excluded, are the same bits.

use super::node::{Node, WIDTH};
#[cfg(test)]
use super::node::Child;
use super::triangle::Tri4;
#[cfg(test)]
use super::Plane;
use glam::{Vec3, Vec3A};
use std::collections::HashMap;

/// A slot holding no single axis plane (and a plane that is no labelled axis plane).
pub const NO_PLANE: u16 = u16::MAX;

/// A normal counts as axial when both other components are zero and this one exceeds this.
const AXIAL: f32 = 0.999_999;
const _: () = assert!(AXIAL * AXIAL > super::PARALLEL, "axial normals must pass the parallel test");

/// An axis plane `x_axis = c`: the axis and the bits of `c` (`-0.0` taken as `0.0`).
type AxisPlane = (usize, u32);

/// The axis of `normal` if it is axial.
fn axis_of(normal: Vec3A) -> Option<usize> {
    let axis = normal.abs().max_position();
    let others_zero = (0..3).all(|a| a == axis || normal[a] == 0.0);
    (others_zero && normal[axis].abs() > AXIAL).then_some(axis)
}

fn axis_plane(normal: Vec3A, point: Vec3A) -> Option<AxisPlane> {
    axis_of(normal).map(|axis| (axis, (point[axis] + 0.0).to_bits()))
}

/// The ids of the axis planes that label some slot.
#[derive(Default)]
pub struct AxisPlanes {
    ids: HashMap<AxisPlane, u16>,
}

impl AxisPlanes {
    /// Labels every slot of `nodes` (children after their parents, as [`super::build`] emits
    /// them) whose primitives, in `blocks`, all lie in one axis plane.
    pub fn label(nodes: &mut [Node], blocks: &[Tri4]) -> AxisPlanes {
        let mut planes = AxisPlanes::default();
        // The plane of each node's whole subtree, filled from the last node up.
        let mut subtree: Vec<Option<AxisPlane>> = vec![None; nodes.len()];
        for index in (0..nodes.len()).rev() {
            let node = &mut nodes[index];
            let mut common: Option<Option<AxisPlane>> = None;
            for slot in (0..WIDTH).filter(|slot| node.valid >> slot & 1 == 1) {
                let plane = match node.children[slot].decode() {
                    Ok((first, count)) => leaf_plane(blocks, first, count),
                    Err(child) => subtree[child],
                };
                node.planes[slot] = plane.map_or(NO_PLANE, |plane| planes.id(plane));
                common = Some(if common.is_none_or(|c| c == plane) { plane } else { None });
            }
            subtree[index] = common.flatten();
        }
        planes
    }

    /// The id of `plane`, a new one if it has none; [`NO_PLANE`] once ids run out.
    fn id(&mut self, plane: AxisPlane) -> u16 {
        let next = self.ids.len();
        if next >= NO_PLANE as usize {
            return self.ids.get(&plane).copied().unwrap_or(NO_PLANE);
        }
        *self.ids.entry(plane).or_insert(next as u16)
    }

    /// The id of the plane through `point` with unit `normal`, if it labels some slot.
    pub fn find(&self, normal: Vec3, point: Vec3) -> u16 {
        axis_plane(normal.into(), point.into()).and_then(|plane| self.ids.get(&plane).copied()).unwrap_or(NO_PLANE)
    }
}

/// The axis plane of every primitive of a leaf, if they share one.
fn leaf_plane(blocks: &[Tri4], first: usize, count: usize) -> Option<AxisPlane> {
    let mut lanes = (0..count).map(|lane| {
        let (normal, v0) = blocks[first + lane / 4].lane_plane(lane % 4);
        axis_plane(normal, v0)
    });
    let plane = lanes.next()??;
    lanes.all(|other| other == Some(plane)).then_some(plane)
}

impl Node {
    /// The mask of slots labelled with plane `id` (none for [`NO_PLANE`]).
    #[inline(always)]
    pub fn in_plane(&self, id: u16) -> u32 {
        if id == NO_PLANE {
            return 0;
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: SSE2 is part of x86_64; the load reads the 16 bytes of `planes`.
        unsafe {
            use std::arch::x86_64::*;
            let labels = _mm_loadu_si128(self.planes.as_ptr() as *const __m128i);
            let equal = _mm_cmpeq_epi16(labels, _mm_set1_epi16(id as i16));
            (_mm_movemask_epi8(_mm_packs_epi16(equal, _mm_setzero_si128())) & 0xff) as u32
        }
        #[cfg(not(target_arch = "x86_64"))]
        self.planes.iter().enumerate().fold(0, |mask, (slot, &label)| mask | ((label == id) as u32) << slot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::Bundle;
    use crate::bvh::Accel;

    fn accel_of(job: &str) -> Accel {
        let bundle = match job {
            "" => Bundle::embedded(),
            job => Bundle::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(job)).unwrap(),
        };
        Accel::build(&bundle.scene(&bundle.job().unwrap()).unwrap())
    }

    /// The lanes of every leaf below `child`, as `(block, lane mask)`.
    fn leaves_below(accel: &Accel, child: Child, out: &mut Vec<(usize, u32)>) {
        match child.decode() {
            Ok((first, count)) => {
                for b in 0..count.div_ceil(4) {
                    out.push((first + b, (1u32 << (count - 4 * b).min(4)) - 1));
                }
            }
            Err(node) => {
                let node = &accel.nodes[node];
                for slot in (0..WIDTH).filter(|slot| node.valid >> slot & 1 == 1) {
                    leaves_below(accel, node.children[slot], out);
                }
            }
        }
    }

    /// The invariant the cull rests on: every primitive below a slot labelled with a plane is
    /// excluded by that plane, made as rendering makes it (either orientation of the normal).
    fn check_labels(accel: &Accel) -> usize {
        let mut labelled = 0;
        for (&(axis, bits), &id) in &accel.axis_planes.ids {
            let mut point = Vec3::ZERO;
            point[axis] = f32::from_bits(bits);
            let planes = [1.0, -1.0].map(|sign| accel.plane(Vec3::AXES[axis] * sign, point));
            assert!(planes.iter().all(|p| p.label == id), "plane {axis} {point} is not found by its id {id}");
            for node in &accel.nodes {
                for slot in (0..WIDTH).filter(|&slot| node.planes[slot] == id) {
                    labelled += 1;
                    assert!(node.in_plane(id) >> slot & 1 == 1, "slot {slot} labelled {id} is not in the mask");
                    let mut leaves = Vec::new();
                    leaves_below(accel, node.children[slot], &mut leaves);
                    for (block, lanes) in leaves {
                        for plane in &planes {
                            let excluded = accel.excluded4(&accel.blocks[block], plane);
                            assert_eq!(excluded & lanes, lanes, "block {block} below a slot labelled {id} leaves the plane");
                        }
                    }
                }
            }
        }
        labelled
    }

    #[test]
    fn labelled_subtrees_lie_in_their_planes() {
        for job in ["", "../scenes/paper/job.toml", "../scenes/convex_room/job.toml"] {
            let accel = accel_of(job);
            let labelled = check_labels(&accel);
            assert!(labelled > 0 || job.contains("convex"), "no slot of {job:?} is labelled: the test checks nothing");
        }
    }

    #[test]
    fn only_exact_axis_planes_are_labelled() {
        let accel = accel_of("../scenes/paper/job.toml");
        let (&(axis, bits), _) = accel.axis_planes.ids.iter().next().expect("the paper room has axis planes");
        let mut point = Vec3::ZERO;
        point[axis] = f32::from_bits(bits);
        assert!(accel.plane(Vec3::AXES[axis], point).label != NO_PLANE);
        // A normal a rounding off the axis, or a point a rounding off the plane: no label.
        let mut tilted = Vec3::AXES[axis];
        tilted[(axis + 1) % 3] = 1e-30;
        assert_eq!(accel.plane(tilted, point).label, NO_PLANE);
        let mut beside = point;
        beside[axis] = f32::from_bits(bits).next_up();
        assert_eq!(accel.plane(Vec3::AXES[axis], beside).label, NO_PLANE);
        assert_eq!(Plane::new(Vec3::AXES[axis], point).label, NO_PLANE, "Plane::new never labels");
    }
}
