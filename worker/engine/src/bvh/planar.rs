//! Flat subtrees: the scene's coplanar patches form plane classes, every patch's rays ignore its
//! class's one plane ([`super::Accel::patch_planes`]), and a node slot whose primitives that
//! plane excludes, every one, carries the class's id ([`Node::planes`]). A ray leaving a patch
//! culls those slots untested: a room's walls, whose boxes a ray leaving them starts in, and
//! whose leaves' every hit the plane exclusion used to drop (a fifth of all leaf tests on the
//! paper scene).
//!
//! The cull changes no answer. A slot is labelled with class `k` only when [`Tri4::in_plane`]
//! (`excluded_lanes`, the test traversals run) excludes every primitive below it from the
//! class's plane, checked at build; a ray carries label `k` only with that very plane. So the
//! primitives of a culled slot would all be excluded anyway, and answers — the least
//! `(t, patch)`, or the any-hit, over the primitives not excluded — are the same bits.
//!
//! A class's plane is that of its first patch (`Plane::new(normal, vertices[0])`); the other
//! patches of the class trade theirs for it. Patches join a class by the plane's normal and
//! offset rounded to `1e-4` (of the scene's scale for the offset), and only where the class's
//! plane excludes every one of their own primitives ([`PlaneClasses::of`]): in a precise scene
//! they lie in one plane to well within the exclusion's own tolerances (`PARALLEL`,
//! `plane_eps`) and all join; in one whose coordinates carry rounding, a patch the class's plane
//! would not exclude starts a class of its own. Patches on one
//! axis-aligned plane all have that exact plane (or its negation, which excludes the same
//! triangles), so there nothing changes at all (`tests::axis_aligned_patches_keep_their_planes`).

use super::node::{Node, WIDTH};
use super::sah;
use super::triangle::{Tri, Tri4};
use super::{excluded_lanes, excludes, leaf_of, Plane};
use crate::scene::Scene;
use std::collections::HashMap;

/// The label of a slot not culled for any class (and of a plane of no class).
pub const NO_PLANE: u16 = u16::MAX;

/// The scene's plane classes.
pub struct PlaneClasses {
    /// Each class's plane, labelled with its id.
    planes: Vec<Plane>,
    /// Each patch's class, or [`NO_PLANE`] once ids run out.
    of_patch: Vec<u16>,
    /// The classes by their planes' bits, for planes made elsewhere (the light's).
    by_bits: HashMap<[u32; 4], u16>,
}

/// A plane's bits: normal and offset.
fn bits(plane: &Plane) -> [u32; 4] {
    [plane.normal.x, plane.normal.y, plane.normal.z, plane.offset].map(f32::to_bits)
}

impl PlaneClasses {
    /// Groups the scene's patches by plane. `primitives` are the scene's, in patch order (as
    /// [`super::primitives`] makes them); a patch joins the class of its plane's key only if
    /// the class's plane excludes every one of its primitives, by the exclusion the traversals
    /// run with tolerance `plane_eps`, and else starts a class of its own plane. So a ray leaving
    /// a patch never meets the patch again, however imprecise the scene's coordinates: patches of
    /// one key may lie in planes farther apart than `plane_eps` (a wall whose vertices carry
    /// the rounding of 6-digit numbers), and a ray that re-hits its own patch turns back out
    /// through the wall it has just left (such rooms leaked a few percent of their rays).
    pub fn of(scene: &Scene, primitives: &[Tri], plane_eps: f32) -> PlaneClasses {
        let scale = scene.scale() as f64;
        let mut classes = PlaneClasses { planes: Vec::new(), of_patch: Vec::new(), by_bits: HashMap::new() };
        let mut by_key: HashMap<[i64; 4], u16> = HashMap::new();
        let mut rest = primitives;
        for (index, patch) in scene.patches.iter().enumerate() {
            let count = rest.iter().take_while(|tri| tri.patch as usize == index).count();
            let (own_primitives, later) = rest.split_at(count);
            rest = later;
            let own = Plane::new(patch.normal, patch.vertices[0]);
            let key = key(&own, scale);
            let excludes_all = |plane: &Plane| own_primitives.iter().all(|tri| excludes(plane, tri, plane_eps));
            let id = match by_key.get(&key) {
                Some(&id) if excludes_all(&classes.planes[id as usize]) => id,
                _ if classes.planes.len() < NO_PLANE as usize => {
                    let id = classes.planes.len() as u16;
                    by_key.insert(key, id);
                    classes.by_bits.entry(bits(&own)).or_insert(id);
                    classes.planes.push(Plane { label: id, ..own });
                    id
                }
                _ => NO_PLANE,
            };
            classes.of_patch.push(id);
        }
        assert!(rest.is_empty(), "primitives of patches beyond the scene's");
        classes
    }

    /// Each class's plane, labelled with its id (the class of id `k` is `planes()[k]`).
    pub fn planes(&self) -> &[Plane] {
        &self.planes
    }

    /// The class of patch `index`, if it has one.
    pub fn of_patch(&self, index: usize) -> Option<u16> {
        self.of_patch.get(index).copied().filter(|&id| id != NO_PLANE)
    }

    /// Each primitive's class for the builder (`sah.rs`), [`sah::MIXED`] where its patch has none.
    pub fn of_primitives(&self, primitives: &[Tri]) -> Vec<u32> {
        primitives.iter().map(|tri| self.of_patch(tri.patch as usize).map_or(sah::MIXED, u32::from)).collect()
    }

    /// The class whose plane is exactly `plane`, if any.
    pub fn find(&self, plane: &Plane) -> u16 {
        self.by_bits.get(&bits(plane)).copied().unwrap_or(NO_PLANE)
    }

    /// Labels every slot of `nodes` (children after their parents, as `build` emits them)
    /// whose primitives, in `blocks`, one class's plane excludes, by the exclusion the
    /// traversals run with tolerance `plane_eps`.
    pub fn label(&self, nodes: &mut [Node], blocks: &[Tri4], plane_eps: f32) {
        // The class of each node's whole subtree, filled from the last node up.
        let mut subtree = vec![NO_PLANE; nodes.len()];
        for index in (0..nodes.len()).rev() {
            let node = &mut nodes[index];
            let mut common = None;
            for slot in (0..WIDTH).filter(|slot| node.valid >> slot & 1 == 1) {
                let id = match node.children[slot].decode() {
                    Ok((first, count)) => self.leaf_class(leaf_of(blocks, first, count), count, plane_eps),
                    Err(child) => subtree[child],
                };
                node.planes[slot] = id;
                common = Some(if common.is_none_or(|c| c == id) { id } else { NO_PLANE });
            }
            subtree[index] = common.unwrap_or(NO_PLANE);
        }
    }

    /// The class of a leaf's first primitive, if its plane excludes all of the leaf's.
    fn leaf_class(&self, blocks: &[Tri4], count: usize, plane_eps: f32) -> u16 {
        let Some(&id) = self.of_patch.get(blocks[0].patch[0] as usize) else { return NO_PLANE };
        let Some(plane) = self.planes.get(id as usize) else { return NO_PLANE };
        let lanes = (1u32 << count) - 1;
        if excluded_lanes(blocks, plane, plane_eps) & lanes == lanes {
            id
        } else {
            NO_PLANE
        }
    }
}

/// Which class a plane joins: its normal with the sign that makes the largest component
/// positive, and offset to match, rounded to `1e-4` (the offset to `1e-4` of `scale`).
fn key(plane: &Plane, scale: f64) -> [i64; 4] {
    let n = plane.normal.as_dvec3();
    let largest = n.abs().max_position();
    let sign = if n[largest] < 0.0 { -1.0 } else { 1.0 };
    let round = |x: f64, unit: f64| (x * sign / unit).round() as i64;
    [round(n.x, 1e-4), round(n.y, 1e-4), round(n.z, 1e-4), round(plane.offset as f64, 1e-4 * scale)]
}

impl Node {
    /// The mask of slots labelled with class `id` (none for [`NO_PLANE`]).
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
    use crate::bvh::{node::Child, tilted_room, Accel};

    fn scene(job: &str) -> Scene {
        let bundle = match job {
            "" => Bundle::embedded(),
            job => Bundle::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(job)).unwrap(),
        };
        bundle.scene(&bundle.job().unwrap()).unwrap()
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

    /// The invariant the cull rests on: every primitive below a slot labelled with a class is
    /// excluded by the class's plane, the plane its patches' rays carry. Returns the share of
    /// slots labelled.
    fn check_labels(scene: &Scene) -> f64 {
        let accel = Accel::build(scene);
        let planes = accel.patch_planes(scene);
        let (mut labelled, mut slots) = (0, 0);
        for node in &accel.nodes {
            for slot in (0..WIDTH).filter(|slot| node.valid >> slot & 1 == 1) {
                slots += 1;
                let id = node.planes[slot];
                if id == NO_PLANE {
                    continue;
                }
                labelled += 1;
                assert_eq!(node.in_plane(id) >> slot & 1, 1, "slot {slot} labelled {id} is not in the mask");
                let plane = accel.classes.planes[id as usize];
                assert!(
                    planes.iter().any(|p| p.label == id && p.offset == plane.offset),
                    "no patch carries class {id}"
                );
                let mut leaves = Vec::new();
                leaves_below(&accel, node.children[slot], &mut leaves);
                for (block, lanes) in leaves {
                    let excluded = accel.excluded4(&accel.blocks[block], &plane);
                    assert_eq!(excluded & lanes, lanes, "block {block} below a slot of class {id} leaves its plane");
                }
            }
        }
        labelled as f64 / slots as f64
    }

    #[test]
    fn labelled_subtrees_lie_in_their_planes() {
        for (name, scene) in
            [("cornell", scene("")), ("paper", scene("../../scenes/paper/job.toml")), ("tilted", tilted_room())]
        {
            let share = check_labels(&scene);
            assert!(share > 0.2, "only {share:.3} of {name}'s slots are labelled: the test checks little");
        }
    }

    /// On axis-aligned faces a patch's class plane excludes what its own plane does: the same
    /// normal and offset, or both negated (the exclusion is two-sided).
    #[test]
    fn axis_aligned_patches_keep_their_planes() {
        let scene = scene("../../scenes/paper/job.toml");
        let accel = Accel::build(&scene);
        for (patch, class) in scene.patches.iter().zip(accel.patch_planes(&scene)) {
            let own = Plane::new(patch.normal, patch.vertices[0]);
            let same = class.normal == own.normal && class.offset == own.offset;
            let negated = class.normal == -own.normal && class.offset == -own.offset;
            assert!(same || negated, "patch on face {} trades its plane for another", patch.face);
            assert_ne!(class.label, NO_PLANE);
        }
    }

    /// The distinct ray planes are the classes' planes, one each (the paper room has 125, for
    /// 11,115 patches), and each patch's index names its class's plane; in the tilted room too.
    #[test]
    fn ray_planes_are_the_classes_planes() {
        for scene in [scene("../../scenes/paper/job.toml"), tilted_room()] {
            let accel = Accel::build(&scene);
            let (planes, of_patch) = accel.ray_planes(&scene);
            assert_eq!(of_patch.len(), scene.patches.len());
            assert!(
                planes.len() * 50 < scene.patches.len(),
                "{} planes for {} patches",
                planes.len(),
                scene.patches.len()
            );
            for (id, plane) in planes.iter().enumerate() {
                assert_eq!(plane.label as usize, id, "a class's plane carries its id");
            }
            for (patch, &index) in of_patch.iter().enumerate() {
                assert_eq!(Some(index as u16), accel.classes.of_patch(patch));
            }
        }
    }

    /// Planes made elsewhere get a label only when they are exactly a class's plane.
    #[test]
    fn only_exact_class_planes_are_found() {
        let scene = scene("../../scenes/paper/job.toml");
        let accel = Accel::build(&scene);
        let patch = &scene.patches[0];
        let plane = accel.plane(patch.normal, patch.vertices[0]);
        assert_eq!(plane.label, accel.patch_planes(&scene)[0].label);
        let beside = patch.vertices[0] + patch.normal * 1e-3;
        assert_eq!(accel.plane(patch.normal, beside).label, NO_PLANE);
        assert_eq!(Plane::new(patch.normal, patch.vertices[0]).label, NO_PLANE, "Plane::new never labels");
    }
}
