//! Ray queries over the patches: nearest hit and any-hit occlusion, on an obvhs CwBvh.
//!
//! Two measured traps of obvhs 0.4 are handled here (DEVELOPERS.md):
//! - `medium_build()` builds a poor tree on grid-like scenes: we use it with
//!   `search_depth_threshold = 0`.
//! - CwBvh traversal ignores `ray.tmin` and culls nodes closer than a hard-coded `1e-4`, so a ray
//!   leaving a floor point next to a wall could miss the wall. Every ray therefore starts
//!   [`Accel::backoff`] *behind* its true origin, with `tmin = backoff`: nothing is culled past
//!   the true origin, and the triangle test (ours) honours `tmin` exactly.
//!
//! Self-hits are rejected by plane, not by distance: a hit on a triangle coplanar with the
//! surface a ray leaves (the source patch and its coplanar neighbours, or the light's plane) is
//! ignored, since a ray leaving a plane cannot truly hit that plane again. Near-corner hits at
//! any distance are kept.

use crate::scene::Scene;
use glam::{Vec3, Vec3A};
use obvhs::cwbvh::builder::build_cwbvh_from_tris;
use obvhs::cwbvh::CwBvh;
use obvhs::ray::{Ray, RayHit};
use obvhs::triangle::Triangle;
use obvhs::BvhBuildParams;
use std::time::Duration;

/// Barycentric tolerance of the triangle test: neighbouring triangles overlap by this much
/// instead of leaving cracks along shared edges.
const BARY_EPS: f32 = 1e-6;

/// A plane `normal . x = offset` whose coplanar triangles a ray ignores.
#[derive(Clone, Copy, Debug)]
pub struct Plane {
    pub normal: Vec3A,
    pub offset: f32,
}

impl Plane {
    /// Excludes nothing.
    pub const NONE: Plane = Plane { normal: Vec3A::ZERO, offset: 0.0 };
    pub fn new(normal: Vec3, point: Vec3) -> Plane {
        Plane { normal: normal.into(), offset: normal.dot(point) }
    }
}

#[derive(Clone, Copy, Debug)]
struct Tri {
    v0: Vec3A,
    e1: Vec3A,
    e2: Vec3A,
    normal: Vec3A,
    patch: u32,
}

impl Tri {
    /// Möller–Trumbore with a small barycentric tolerance; `INFINITY` for a miss.
    #[inline(always)]
    fn intersect(&self, ray: &Ray) -> f32 {
        let p = ray.direction.cross(self.e2);
        let det = self.e1.dot(p);
        if det == 0.0 {
            return f32::INFINITY;
        }
        let inv = 1.0 / det;
        let s = ray.origin - self.v0;
        let u = s.dot(p) * inv;
        if !(u >= -BARY_EPS && u <= 1.0 + BARY_EPS) {
            return f32::INFINITY;
        }
        let q = s.cross(self.e1);
        let v = ray.direction.dot(q) * inv;
        if !(v >= -BARY_EPS && u + v <= 1.0 + BARY_EPS) {
            return f32::INFINITY;
        }
        let t = self.e2.dot(q) * inv;
        if t >= ray.tmin && t < ray.tmax {
            t
        } else {
            f32::INFINITY
        }
    }
}

/// A nearest hit: the patch and the distance from the true origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub patch: u32,
    pub distance: f32,
}

/// The acceleration structure over a scene's triangles.
pub struct Accel {
    bvh: CwBvh,
    /// Triangles in BVH primitive order (so traversal indices address them directly).
    tris: Vec<Tri>,
    /// How far behind its origin every ray starts (> obvhs's 1e-4 node cull).
    backoff: f32,
    /// Distance under which a parallel triangle counts as coplanar with an excluded plane.
    plane_eps: f32,
}

impl Accel {
    pub fn build(scene: &Scene) -> Accel {
        let mut tris = Vec::new();
        let mut shapes = Vec::new();
        for (index, patch) in scene.patches.iter().enumerate() {
            for [a, b, c] in patch.fan() {
                let (a, b, c) = (Vec3A::from(a), Vec3A::from(b), Vec3A::from(c));
                shapes.push(Triangle { v0: a, v1: b, v2: c });
                tris.push(Tri { v0: a, e1: b - a, e2: c - a, normal: patch.normal.into(), patch: index as u32 });
            }
        }
        let mut params = BvhBuildParams::medium_build();
        params.search_depth_threshold = 0;
        let bvh = build_cwbvh_from_tris(&shapes, params, &mut Duration::default());
        let ordered = bvh.primitive_indices.iter().map(|&i| tris[i as usize]).collect();
        let scale = scene.scale();
        Accel { bvh, tris: ordered, backoff: 2e-4 + scale * 1e-6, plane_eps: scale * 1e-5 }
    }

    #[inline(always)]
    fn excluded(&self, tri: &Tri, plane: &Plane) -> bool {
        tri.normal.dot(plane.normal).abs() > 0.99999 && (plane.normal.dot(tri.v0) - plane.offset).abs() < self.plane_eps
    }

    #[inline(always)]
    fn ray(&self, origin: Vec3, direction: Vec3, max: f32) -> Ray {
        let d = Vec3A::from(direction);
        Ray::new(Vec3A::from(origin) - d * self.backoff, d, self.backoff, max)
    }

    /// The nearest patch hit along the unit `direction`, ignoring triangles in `skip`'s plane.
    #[inline]
    pub fn nearest(&self, origin: Vec3, direction: Vec3, skip: &Plane) -> Option<Hit> {
        let ray = self.ray(origin, direction, f32::INFINITY);
        let mut hit = RayHit::none();
        let found = self.bvh.ray_traverse(ray, &mut hit, |r, id| {
            let tri = &self.tris[id];
            let t = tri.intersect(r);
            if t < f32::INFINITY && self.excluded(tri, skip) {
                f32::INFINITY
            } else {
                t
            }
        });
        found.then(|| Hit { patch: self.tris[hit.primitive_id as usize].patch, distance: hit.t - self.backoff })
    }

    /// Whether anything blocks the open segment `from -> to`, ignoring triangles in either
    /// end's plane. Any-hit: stops at the first blocker.
    #[inline]
    pub fn occluded(&self, from: Vec3, from_plane: &Plane, to: Vec3, to_plane: &Plane) -> bool {
        let delta = to - from;
        let length = delta.length();
        if !(length > 0.0) {
            return false;
        }
        let ray = self.ray(from, delta / length, self.backoff + length);
        !self.bvh.ray_traverse_miss(ray, |r, id| {
            let tri = &self.tris[id];
            let t = tri.intersect(r);
            if t < f32::INFINITY && (self.excluded(tri, from_plane) || self.excluded(tri, to_plane)) {
                f32::INFINITY
            } else {
                t
            }
        })
    }

    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }
}
