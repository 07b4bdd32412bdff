//! Which side of a patch: the side a ray arrives on, and how a job's accumulator rows map to
//! patches and sides (docs/method.md §5).
//!
//! Patches are two-sided: a walk reflects into the side it arrived on. With `sides = "one"`
//! (the default) a patch has one accumulator row that gathers the light arriving on both
//! sides; with `sides = "split"` it has two, front and back, each gathering only the light
//! arriving on its side: row `2 i` is the front of patch `i` (the side its normal, the OBJ
//! winding's, points to), row `2 i + 1` its back.

use glam::Vec3;

/// The side of a patch a ray arrives on: the front is the side its normal points to, reached by
/// a ray travelling against the normal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arrival {
    Front,
    Back,
}

impl Arrival {
    /// The side a ray in `direction` reaches a patch of `normal` on. The walk's reflection, its
    /// deposit's row and the reuse side rule all use this one test (the same f32 operations),
    /// so they always agree.
    #[inline(always)]
    pub fn of(direction: Vec3, normal: Vec3) -> Arrival {
        if direction.dot(normal) < 0.0 {
            Arrival::Front
        } else {
            Arrival::Back
        }
    }

    /// +1 on the front, -1 on the back: a ray from `x` reaches `y` on this side where
    /// `(y - x) . normal * sign < 0`.
    #[inline(always)]
    pub fn sign(self) -> f64 {
        match self {
            Arrival::Front => 1.0,
            Arrival::Back => -1.0,
        }
    }
}

/// How many values a patch has: one for both sides, or one per side.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Sides {
    /// One row per patch: light arriving on either side (the default, and every version
    /// before 0.5.0).
    #[default]
    One,
    /// Two rows per patch, front (`2 i`) then back (`2 i + 1`).
    Split,
}

impl Sides {
    pub fn name(self) -> &'static str {
        match self {
            Sides::One => "one",
            Sides::Split => "split",
        }
    }

    /// Rows per patch.
    #[inline(always)]
    pub fn per_patch(self) -> usize {
        match self {
            Sides::One => 1,
            Sides::Split => 2,
        }
    }

    /// The accumulator row of `patch` for light arriving on `arrival` (called only where the
    /// sides are split, so a walk with one side reads no surface for it).
    #[inline(always)]
    pub fn row(self, patch: usize, arrival: impl FnOnce() -> Arrival) -> usize {
        match self {
            Sides::One => patch,
            Sides::Split => 2 * patch + (arrival() == Arrival::Back) as usize,
        }
    }

    /// The patch a row belongs to, and its side (`None`: both sides, `sides = "one"`).
    #[inline(always)]
    pub fn patch_of(self, row: usize) -> (usize, Option<Arrival>) {
        match self {
            Sides::One => (row, None),
            Sides::Split => (row / 2, Some(if row % 2 == 0 { Arrival::Front } else { Arrival::Back })),
        }
    }

    /// What the rows of the outputs are, for `run.json`.
    pub fn describe_rows(self) -> &'static str {
        match self {
            Sides::One => "row i is patch i (light arriving on both sides)",
            Sides::Split => "row 2i is the front of patch i (the side its normal points to), row 2i+1 its back",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_and_patches_round_trip() {
        for patch in [0, 1, 7, 1 << 24] {
            for arrival in [Arrival::Front, Arrival::Back] {
                assert_eq!(Sides::One.patch_of(Sides::One.row(patch, || arrival)), (patch, None));
                assert_eq!(Sides::Split.patch_of(Sides::Split.row(patch, || arrival)), (patch, Some(arrival)));
            }
        }
        let normal = Vec3::Y;
        assert_eq!(Arrival::of(-Vec3::Y, normal), Arrival::Front);
        assert_eq!(Arrival::of(Vec3::Y, normal), Arrival::Back);
    }
}
