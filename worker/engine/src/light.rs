//! The rectangular Lambertian emitter and its pose per frame (docs/method.md §1).
//!
//! Frame `k` has the light at centre `c_k`; the point with local coordinates `(s, t)` in
//! `[-1/2, 1/2]^2` is `x_k(s, t) = c_k + s u_k + t v_k`. It emits from the side `u_k x v_k` only
//! and is not geometry: it neither blocks nor reflects.

use glam::{DVec3, Vec3};

/// The light in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LightPose {
    pub centre: Vec3,
    pub u: Vec3,
    pub v: Vec3,
    /// Unit emitting normal, `u x v / |u x v|`.
    pub normal: Vec3,
    /// `A_L = |u x v|`.
    pub area: f32,
    /// Total emitted power `Phi_k`, W per channel.
    pub power: Vec3,
}

impl LightPose {
    pub fn new(centre: Vec3, u: Vec3, v: Vec3, power: Vec3) -> Self {
        let cross = u.cross(v);
        let area = cross.length();
        assert!(area > 0.0, "a light needs a positive area (validated by the job reader)");
        LightPose { centre, u, v, normal: cross / area, area, power }
    }

    /// `x_k(s, t) = c_k + s u + t v`, with `(s, t)` in `[-1/2, 1/2]^2`.
    #[inline]
    pub fn point(&self, s: f32, t: f32) -> Vec3 {
        self.centre + s * self.u + t * self.v
    }

    /// The emitter's corners, counter-clockwise about `normal`.
    pub fn corners(&self) -> [Vec3; 4] {
        [self.point(-0.5, -0.5), self.point(0.5, -0.5), self.point(0.5, 0.5), self.point(-0.5, 0.5)]
    }
}

/// The animated light: one pose per frame (`n = poses.len()`).
#[derive(Clone, Debug, PartialEq)]
pub struct Light {
    pub poses: Vec<LightPose>,
    /// Each pose's centre as the job gives it, in f64 (the poses hold it rounded to f32): what
    /// [`Light::relative_to`] moves.
    pub exact_centres: Vec<DVec3>,
}

impl Light {
    pub fn new(poses: Vec<LightPose>) -> Self {
        let exact_centres = poses.iter().map(|pose| pose.centre.as_dvec3()).collect();
        Light::with_exact_centres(poses, exact_centres)
    }

    /// A light whose centres, before rounding to f32, were `exact_centres`.
    pub fn with_exact_centres(poses: Vec<LightPose>, exact_centres: Vec<DVec3>) -> Self {
        assert!(!poses.is_empty(), "a light needs at least one frame (validated by the job reader)");
        assert_eq!(poses.len(), exact_centres.len(), "one exact centre per pose");
        Light { poses, exact_centres }
    }

    /// The first `n` poses.
    pub fn first(&self, n: usize) -> Light {
        Light::with_exact_centres(self.poses[..n].to_vec(), self.exact_centres[..n].to_vec())
    }

    /// The light in the coordinates of a scene measured from `origin` ([`crate::scene::Scene::origin`]):
    /// itself for the world's origin, else every centre moved in f64 and then rounded.
    pub fn relative_to(&self, origin: DVec3) -> Light {
        if origin == DVec3::ZERO {
            return self.clone();
        }
        let exact_centres: Vec<DVec3> = self.exact_centres.iter().map(|&c| c - origin).collect();
        let poses = (self.poses.iter().zip(&exact_centres))
            .map(|(pose, centre)| LightPose { centre: centre.as_vec3(), ..*pose })
            .collect();
        Light::with_exact_centres(poses, exact_centres)
    }

    /// The largest power of any channel in any frame; deposits are stored relative to it.
    pub fn reference_power(&self) -> f64 {
        let max = self.poses.iter().map(|p| p.power.max_element()).fold(0.0f32, f32::max);
        if max > 0.0 {
            max as f64
        } else {
            1.0
        }
    }
}
