//! What a walk reads of the patch it hits at each bounce ([`Surface`]), and the surfaces of all
//! patches in one of two layouts ([`Surfaces`]).
//!
//! The surfaces are read at random, one per bounce, and share the cache with the BVH, so their
//! footprint counts: the smaller, the faster (`docs/engine-notes.md#surfaces`). Most patches of a scene share their surface with many others (a wall split
//! into cells: one reflectance, one normal, one plane; the paper room has 143 distinct surfaces
//! for 11,115 patches, the Cornell box 224 for 1,914), so where they do, each patch keeps only a
//! 2-byte index into a table of the distinct ones, which stays in L1: [`Surfaces::Shared`].

use crate::sampling::basis_factor;
use crate::scene::Scene;
use glam::Vec3;
use std::collections::HashMap;

/// What a walk reads of a patch at each bounce, in half a cache line: its reflectance, its
/// normal (the patch's own, for the walk's side and the reuse weights' `cos theta_y`), the
/// division of that normal's tangent frame, precomputed (one division fewer between a hit and
/// its next ray), and which plane its rays ignore ([`crate::bvh::Accel::ray_planes`]: its plane
/// class's, labelled for culling; the paper room has 125, a table that stays in L1). The patches
/// themselves (72 bytes each) are read only by the discrete walk.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
pub(super) struct Surface {
    pub(super) reflectance: [f32; 3],
    pub(super) normal: Vec3,
    /// [`basis_factor`]`(normal)`, the division of the tangent frame of either side.
    pub(super) basis_factor: f32,
    /// The index of the plane its rays ignore in the renderer's `ray_planes`.
    pub(super) plane: u32,
}

const _: () = assert!(std::mem::size_of::<Surface>() == 32, "a surface is half a cache line");

impl Surface {
    /// The surface's bits, which patches sharing it have equal.
    fn key(&self) -> ([u32; 3], [u32; 3], u32) {
        (self.reflectance.map(f32::to_bits), self.normal.to_array().map(f32::to_bits), self.plane)
    }
}

/// The surfaces of all patches.
pub(super) enum Surfaces {
    /// One per patch (given the huge-page hint: a large array read at random).
    Direct(Vec<Surface>),
    /// Patch `i`'s surface is `classes[of_patch[i]]`: where the distinct surfaces are few.
    Shared { of_patch: Vec<u16>, classes: Vec<Surface> },
}

/// Patches per distinct surface from which [`Surfaces::Shared`] is used: below it the table is
/// not much smaller than one surface per patch, and the index costs a dependent load.
const PATCHES_PER_CLASS: usize = 4;

impl Surfaces {
    /// The surfaces of `scene`'s patches, whose rays ignore the ray plane `plane_of_patch[i]`.
    pub(super) fn new(scene: &Scene, plane_of_patch: &[u32]) -> Surfaces {
        let surfaces: Vec<Surface> = (scene.patches.iter().zip(plane_of_patch))
            .map(|(p, &plane)| Surface {
                plane,
                reflectance: p.reflectance,
                normal: p.normal,
                basis_factor: basis_factor(p.normal),
            })
            .collect();
        let mut index = HashMap::new();
        let mut classes = Vec::new();
        let of_patch: Vec<usize> = surfaces
            .iter()
            .map(|surface| {
                *index.entry(surface.key()).or_insert_with(|| {
                    classes.push(*surface);
                    classes.len() - 1
                })
            })
            .collect();
        if classes.len() <= 1 << 16 && classes.len() * PATCHES_PER_CLASS <= surfaces.len() {
            Surfaces::Shared { of_patch: of_patch.into_iter().map(|class| class as u16).collect(), classes }
        } else {
            Surfaces::Direct(crate::pages::copied(&surfaces))
        }
    }

    /// `patch`'s surface.
    #[inline(always)]
    pub(super) fn get(&self, patch: usize) -> &Surface {
        match self {
            Surfaces::Direct(surfaces) => DirectSurfaces(surfaces).surface(patch),
            Surfaces::Shared { of_patch, classes } => SharedSurfaces { of_patch, classes }.surface(patch),
        }
    }
}

/// A layout of [`Surfaces`], which the walk is compiled for, one instance per layout.
pub(super) trait SurfaceTable<'a>: Copy {
    fn surface(self, patch: usize) -> &'a Surface;
    /// Asks the cache for what [`SurfaceTable::surface`] will read first (a hint).
    fn prefetch(self, patch: usize);
}

#[derive(Clone, Copy)]
pub(super) struct DirectSurfaces<'a>(pub(super) &'a [Surface]);

impl<'a> SurfaceTable<'a> for DirectSurfaces<'a> {
    #[inline(always)]
    fn surface(self, patch: usize) -> &'a Surface {
        &self.0[patch]
    }

    #[inline(always)]
    fn prefetch(self, patch: usize) {
        crate::simd::prefetch(self.0.as_ptr().wrapping_add(patch));
    }
}

#[derive(Clone, Copy)]
pub(super) struct SharedSurfaces<'a> {
    pub(super) of_patch: &'a [u16],
    pub(super) classes: &'a [Surface],
}

impl<'a> SurfaceTable<'a> for SharedSurfaces<'a> {
    #[inline(always)]
    fn surface(self, patch: usize) -> &'a Surface {
        &self.classes[self.of_patch[patch] as usize]
    }

    /// The patch's index: the table stays in L1.
    #[inline(always)]
    fn prefetch(self, patch: usize) {
        crate::simd::prefetch(self.of_patch.as_ptr().wrapping_add(patch));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both layouts give every patch its own surface's bits, and the shared one is chosen where
    /// patches share surfaces.
    #[test]
    fn layouts_give_each_patch_its_surface() {
        let bundle = crate::Bundle::embedded();
        let scene = bundle.scene(&bundle.job().unwrap()).unwrap();
        let accel = crate::bvh::Accel::build(&scene);
        let (_, plane_of_patch) = accel.ray_planes(&scene);
        let surfaces = Surfaces::new(&scene, &plane_of_patch);
        assert!(matches!(surfaces, Surfaces::Shared { .. }), "the Cornell box's walls share surfaces");
        for (i, patch) in scene.patches.iter().enumerate() {
            let surface = surfaces.get(i);
            let expected = Surface {
                reflectance: patch.reflectance,
                normal: patch.normal,
                basis_factor: basis_factor(patch.normal),
                plane: plane_of_patch[i],
            };
            assert_eq!(surface.key(), expected.key(), "patch {i}");
            assert_eq!(surface.basis_factor.to_bits(), expected.basis_factor.to_bits(), "patch {i}");
        }
        // Every patch different: one surface each.
        let mut unique = scene.clone();
        let count = unique.patches.len() as f32;
        for (i, patch) in unique.patches.iter_mut().enumerate() {
            patch.reflectance[0] = (i as f32 + 1.0) / (count + 2.0);
        }
        assert!(matches!(Surfaces::new(&unique, &plane_of_patch), Surfaces::Direct(_)));
    }

    /// Walks read the same surfaces from either layout: the same partial, bit for bit, classical
    /// and reuse, on the Cornell box (which shares surfaces) traced once as it is and once with
    /// one surface per patch.
    #[test]
    fn walks_give_the_same_bits_with_either_layout() {
        super::super::tests::assert_same_bits_after(300, |renderer| {
            assert!(matches!(renderer.surfaces, Surfaces::Shared { .. }));
            let direct: Vec<Surface> = (0..renderer.patches()).map(|i| *renderer.surfaces.get(i)).collect();
            renderer.surfaces = Surfaces::Direct(direct);
        });
    }
}
