//! The rectangular Lambertian emitter and its pose per frame (METHOD.md, "The problem").
//!
//! Frame `k` has the light at centre `c_k`; the point with local coordinates `(s, t)` in
//! `[-1/2, 1/2]^2` is `x_k(s, t) = c_k + s u_k + t v_k`. It emits from the side `u_k x v_k` only
//! and is not geometry: it neither blocks nor reflects.

use glam::Vec3;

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
}

impl Light {
    pub fn new(poses: Vec<LightPose>) -> Self {
        assert!(!poses.is_empty(), "a light needs at least one frame (validated by the job reader)");
        Light { poses }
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
