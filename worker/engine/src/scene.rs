//! Patches: the diffuse planar polygons of the scene (docs/method.md §1).
//!
//! Each OBJ face becomes one patch, or — with `patch_size` — a grid of patches:
//! - a quadrilateral `v0 v1 v2 v3` becomes `ceil(|v1-v0|/s) x ceil(|v3-v0|/s)` bilinear cells,
//!   ordered row by row (along `v0->v1` first, then along `v0->v3`);
//! - a triangle becomes `m^2` similar triangles, `m = ceil(longest edge / s)`, ordered by rows
//!   from edge `v0 v1` towards `v2`, each row's upward triangle before its downward one;
//! - a larger polygon is split into a fan of triangles from `v0`, each split as above.
//! A face that is planar but not convex (an L-shaped wall) is still one patch, traced as the
//! triangles of its ear clipping ([`ear_clip`], [`Patch::triangles`]); with a `patch_size`
//! smaller than its diameter, those triangles are split as above instead. A face whose vertices
//! are not in one plane (beyond `1e-4` of its size: the original Cornell box's data has such
//! quads) cannot be one planar patch: it becomes its fan of triangles from `v0`, each then split
//! as above. The scene notes each such face ([`Scene::notes`]).
//! Patch order is the face order of the OBJ, and within a face the order above.

use crate::error::{InputError, Result};
use crate::obj::ObjMesh;
use crate::sampling::uniform_triangle;
use glam::{DVec3, Vec3};

/// Most patches a scene may have.
pub const MAX_PATCHES: usize = 20_000_000;

/// How near a primitive must lie to a patch's plane, as a fraction of the scene's scale, for the
/// rays leaving the patch to ignore it (`bvh::excludes`, which tests a triangle's first corner).
pub const PLANE_EPS: f32 = 1e-5;

/// One diffuse planar patch: a convex polygon, or a simple non-convex one cut into triangles.
#[derive(Clone, Debug, PartialEq)]
pub struct Patch {
    /// Polygon corners, counter-clockwise about `normal`.
    pub vertices: Vec<Vec3>,
    /// The corners (indices into `vertices`) of the triangles of a non-convex polygon (its ear
    /// clipping); `None` for a convex one, whose triangles are its fan from `v0`.
    pub ears: Option<Box<[[u8; 3]]>>,
    /// Unit normal (right-hand rule on the vertex order).
    pub normal: Vec3,
    /// Plane offset: `normal . x = offset` on the patch.
    pub offset: f32,
    /// `A_i`, computed in f64 from the corners.
    pub area: f64,
    /// `rho_i`, each channel in `[0, 1)`.
    pub reflectance: [f32; 3],
    /// Index of the OBJ face the patch came from.
    pub face: usize,
}

impl Patch {
    /// The corners (indices into `vertices`) of the patch's triangles, which cover it exactly
    /// once: its ears, or else its fan `(v0, v_k, v_k+1)`.
    pub fn triangle_corners(&self) -> impl Iterator<Item = [usize; 3]> + '_ {
        let fan = self.ears.is_none().then(|| (1..self.vertices.len() - 1).map(|k| [0, k, k + 1]));
        let ears = self.ears.iter().flat_map(|ears| ears.iter().map(|corners| corners.map(usize::from)));
        fan.into_iter().flatten().chain(ears)
    }

    /// The patch's triangles ([`Patch::triangle_corners`]).
    pub fn triangles(&self) -> impl Iterator<Item = [Vec3; 3]> + '_ {
        self.triangle_corners().map(|corners| corners.map(|i| self.vertices[i]))
    }

    pub fn centroid(&self) -> Vec3 {
        let mut weighted = DVec3::ZERO;
        for [a, b, c] in self.triangles() {
            let area = triangle_area(a, b, c);
            weighted += (a + b + c).as_dvec3() / 3.0 * area;
        }
        (weighted / self.area).as_vec3()
    }

    /// A uniform point of the patch from three uniform numbers (discrete walk mode).
    pub fn uniform_point(&self, u0: f32, u1: f32, u2: f32) -> Vec3 {
        let target = u0 as f64 * self.area;
        let mut sum = 0.0;
        let mut last = [self.vertices[0]; 3];
        for tri in self.triangles() {
            sum += triangle_area(tri[0], tri[1], tri[2]);
            last = tri;
            if target < sum {
                break;
            }
        }
        uniform_triangle(last[0], last[1], last[2], u1, u2)
    }

    /// The patch's largest corner-to-corner distance.
    pub fn diameter(&self) -> f32 {
        let mut d = 0.0f32;
        for a in &self.vertices {
            for b in &self.vertices {
                d = d.max(a.distance(*b));
            }
        }
        d
    }
}

/// The scene's patches.
#[derive(Clone, Debug)]
pub struct Scene {
    pub patches: Vec<Patch>,
    /// Axis-aligned bounds of all patches.
    pub bounds_min: Vec3,
    pub bounds_max: Vec3,
    /// The world point the patches' coordinates are measured from: zero, unless the OBJ lies far
    /// from the world's origin for its size ([`FAR`]). There f32 coordinates would be too coarse
    /// for the tolerances, which follow the scene's size (a unit room at 10 km has a grain of
    /// 1 mm, and rays leaked through its corners), so the scene is moved to the centre of its
    /// bounds, in f64, before its coordinates are rounded to f32; the light and the camera,
    /// given in world coordinates, are moved with it ([`crate::light::Light::relative_to`]).
    /// Answers do not depend on where the world's origin is, only their precision does.
    pub origin: DVec3,
    /// What reading the OBJ changed about its faces, one line each naming the face (the run
    /// summary shows them as warnings).
    pub notes: Vec<String>,
}

/// A scene lies far from the world's origin when a coordinate's magnitude exceeds this many
/// times the diagonal of its bounds. Scenes nearer keep their coordinates as the OBJ gives them
/// (so their bits are those of earlier versions).
pub const FAR: f64 = 4.0;

/// The axis-aligned bounds of `points` (infinite and inverted for none).
fn bounds(points: impl Iterator<Item = Vec3>) -> (Vec3, Vec3) {
    points.fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
}

/// The note for the OBJ's skipped free-form geometry, if it has any.
fn free_form_note(mesh: &ObjMesh) -> Option<String> {
    let skipped = &mesh.free_form;
    (skipped.statements > 0).then(|| {
        format!(
            "{}:{}: free-form geometry skipped ({} statements: {}): relight traces polygons (`f`) only; convert \
             curves and surfaces to polygons",
            mesh.path.display(),
            skipped.first_line,
            skipped.statements,
            skipped.keywords.join(", ")
        )
    })
}

/// What a material lacks (`Kd`) or asks for that relight does not do, one note each.
fn material_notes(material: &crate::obj::Material) -> impl Iterator<Item = String> + '_ {
    let name = &material.name;
    let black = material.reflectance.is_none().then(|| {
        format!("material `{name}` has no `Kd`: it is black (reflects nothing); give it `Kd r g b` in its MTL")
    });
    black.into_iter().chain(material.ignored.iter().map(move |ignored| format!("material `{name}`: {ignored}")))
}

/// The origin a scene with vertices `exact` is measured from ([`Scene::origin`]).
fn origin_of(exact: &[DVec3]) -> DVec3 {
    let (lo, hi) = exact.iter().fold((DVec3::INFINITY, DVec3::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let magnitude = lo.abs().max(hi.abs()).max_element();
    if magnitude > FAR * (hi - lo).length() {
        (lo + hi) * 0.5
    } else {
        DVec3::ZERO
    }
}

/// A face as validated, before `patch_size` splits it: the polygons it is traced as, and its
/// reflectance.
struct ValidFace {
    pieces: Vec<Piece>,
    reflectance: [f32; 3],
    line: usize,
}

impl Scene {
    /// Validates the OBJ's faces and turns them into patches (at most [`MAX_PATCHES`]).
    pub fn from_obj(mesh: &ObjMesh, patch_size: Option<f32>) -> Result<Scene> {
        Scene::from_obj_within(mesh, patch_size, &mut |_| Ok(()))
    }

    /// [`Scene::from_obj`], asking `fits(patches)` before any face is split: the count is exact
    /// (`cell_count` mirrors `split_face`), so a `patch_size` far below the scene's size is
    /// refused before it allocates anything (`crate::budget`).
    pub fn from_obj_within(
        mesh: &ObjMesh,
        patch_size: Option<f32>,
        fits: &mut dyn FnMut(u128) -> Result<()>,
    ) -> Result<Scene> {
        let origin = origin_of(&mesh.exact);
        let local: Vec<Vec3>;
        let positions = if origin == DVec3::ZERO {
            &mesh.positions
        } else {
            local = mesh.exact.iter().map(|&v| (v - origin).as_vec3()).collect();
            &local
        };
        let (faces, notes) = validate_faces(mesh, positions, patch_size)?;
        let count =
            faces.iter().flat_map(|f| &f.pieces).map(|p| cell_count(p, patch_size)).fold(0, u128::saturating_add);
        fits(count)?;
        if count > MAX_PATCHES as u128 {
            return Err(InputError::file(
                &mesh.path,
                format!("{count} patches, more than {MAX_PATCHES}: use a larger patch_size"),
            ));
        }
        let mut patches = Vec::with_capacity(count as usize);
        for (index, face) in faces.into_iter().enumerate() {
            let err = |m: String| InputError::line(&mesh.path, face.line, m);
            let cells = face.pieces.into_iter().flat_map(|piece| match piece.ears {
                Some(_) => vec![piece],
                None => split_face(&piece.corners, patch_size).into_iter().map(Piece::convex).collect(),
            });
            for cell in cells {
                // Cells of a valid face are valid; re-derive their plane from their own corners.
                patches.push(make_patch(cell, face.reflectance, index).ok_or_else(|| {
                    err("patch_size splits this face into cells too small to represent: use a larger patch_size".into())
                })?);
            }
        }
        assert_eq!(patches.len() as u128, count, "the patches counted before splitting are the patches made");
        Ok(Scene { origin, notes, ..Scene::from_patches(patches) })
    }

    pub fn from_patches(patches: Vec<Patch>) -> Scene {
        let (lo, hi) = bounds(patches.iter().flat_map(|p| p.vertices.iter().copied()));
        Scene { patches, bounds_min: lo, bounds_max: hi, origin: DVec3::ZERO, notes: Vec::new() }
    }

    /// The length of the bounds' diagonal: the scene's scale for tolerances.
    pub fn scale(&self) -> f32 {
        (self.bounds_max - self.bounds_min).length().max(f32::MIN_POSITIVE)
    }

    /// Area-weighted mean reflectance over patches and channels, `rho_mean`.
    pub fn mean_reflectance(&self) -> f64 {
        let area: f64 = self.patches.iter().map(|p| p.area).sum();
        let weighted: f64 =
            self.patches.iter().map(|p| p.area * p.reflectance.iter().map(|&r| r as f64).sum::<f64>() / 3.0).sum();
        weighted / area
    }
}

/// Every face checked and cut into the polygons it is traced as, with the scene's notes: what
/// reading changed about a face, and what its material lacks (at the first face using it).
fn validate_faces(
    mesh: &ObjMesh,
    positions: &[Vec3],
    patch_size: Option<f32>,
) -> Result<(Vec<ValidFace>, Vec<String>)> {
    // The scene's scale (its patches' bounds are its faces'), and a quarter of the rays'
    // plane tolerance at that scale: a vertex `off` the mean plane may lie `2 off` from the
    // plane through `v0` that the rays use, and that plane is rounded to f32.
    let (lo, hi) = bounds(mesh.faces.iter().flat_map(|face| face.vertices.iter().map(|&v| positions[v])));
    let flat = 0.25 * (PLANE_EPS * (hi - lo).length()) as f64;
    let (mut faces, mut noted) = (Vec::with_capacity(mesh.faces.len()), Vec::new());
    let mut notes: Vec<String> = free_form_note(mesh).into_iter().collect();
    for face in &mesh.faces {
        let corners: Vec<Vec3> = face.vertices.iter().map(|&v| positions[v]).collect();
        let err = |m: String| InputError::line(&mesh.path, face.line, m);
        let mut note = |what: String| notes.push(format!("{}:{}: {what}", mesh.path.display(), face.line));
        let (pieces, shape) = pieces_of(corners, patch_size, flat).map_err(err)?;
        if let Some(shape) = shape {
            note(shape);
        }
        let material = &mesh.materials[face.material];
        // What the material lacks or asks for in vain, noted at the first face using it.
        if !noted.contains(&face.material) {
            noted.push(face.material);
            material_notes(material).for_each(&mut note);
        }
        faces.push(ValidFace { pieces, reflectance: material.reflectance.unwrap_or([0.0; 3]), line: face.line });
    }
    Ok((faces, notes))
}

/// How many patches a piece becomes: one if it has ears, else the cells [`split_face`] cuts
/// (the same counts, the same skipped fan triangles), counted without making them.
fn cell_count(piece: &Piece, patch_size: Option<f32>) -> u128 {
    let (Some(size), None) = (patch_size, &piece.ears) else {
        return 1;
    };
    let c = &piece.corners;
    match c.len() {
        3 => triangle_cells(c[0], c[1], c[2], size).pow(2),
        4 => cells(c[0].distance(c[1]), size).saturating_mul(cells(c[0].distance(c[3]), size)),
        _ if diameter(c) <= size as f64 => 1,
        _ => fan_triangles(c).map(|k| triangle_cells(c[0], c[k], c[k + 1], size).pow(2)).fold(0, u128::saturating_add),
    }
}

pub fn triangle_area(a: Vec3, b: Vec3, c: Vec3) -> f64 {
    0.5 * (b - a).as_dvec3().cross((c - a).as_dvec3()).length()
}

/// Newell's normal (not normalised): twice the vector area of the polygon.
fn newell(corners: &[Vec3]) -> DVec3 {
    let mut n = DVec3::ZERO;
    for (i, a) in corners.iter().enumerate() {
        let a = a.as_dvec3();
        let b = corners[(i + 1) % corners.len()].as_dvec3();
        n += DVec3::new((a.y - b.y) * (a.z + b.z), (a.z - b.z) * (a.x + b.x), (a.x - b.x) * (a.y + b.y));
    }
    n
}

/// What a valid polygon is ([`check_polygon`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Convex and planar: one patch.
    Planar,
    /// Convex as seen along its mean normal, but its vertices leave its plane by up to `off`,
    /// more than `1e-4` of its size (and the rounding of its coordinates): it is traced as its
    /// fan of triangles, a patch each.
    Warped { off: f64 },
    /// Planar but not convex, its vertices within `off` of its plane: traced as the triangles of
    /// its ear clipping ([`ear_clip`]), one patch if they lie in one plane to the rays'
    /// tolerance, else a patch each (`pieces_of`).
    Concave { off: f64 },
    /// Neither planar nor convex: the triangles of its ear clipping along its mean normal, a
    /// patch each.
    WarpedConcave { off: f64 },
}

/// The largest distance between two of `corners`.
fn diameter(corners: &[Vec3]) -> f64 {
    corners.iter().flat_map(|a| corners.iter().map(move |b| a.as_dvec3().distance(b.as_dvec3()))).fold(0.0, f64::max)
}

/// Twice the signed area of the triangle `(a, b, c)` as seen along `unit`: positive where the
/// corners turn counter-clockwise about it.
fn turn(a: DVec3, b: DVec3, c: DVec3, unit: DVec3) -> f64 {
    (b - a).cross(c - b).dot(unit)
}

/// How far from straight a corner's [`turn`] may be and still count as straight: a vertex on a
/// straight edge, written in f32 (or computed, as T-junction fixes are), leaves the line by its
/// rounding, a few units in the last place of the largest coordinate; classed as a turn, that
/// noise made convex faces "non-convex" and cut them into slivers that `patch_size` could not
/// split (cells of zero area).
fn straight_tolerance(corners: &[Vec3]) -> f64 {
    let diameter = diameter(corners);
    1e-9 * diameter * diameter + 8.0 * f32::EPSILON as f64 * magnitude(corners) * diameter
}

/// The largest coordinate's magnitude: what the corners' rounding to f32 is relative to.
fn magnitude(corners: &[Vec3]) -> f64 {
    corners.iter().map(|c| c.abs().max_element()).fold(0.0f32, f32::max) as f64
}

/// Rejects zero-area polygons, with the fix, and says what the polygon is.
pub fn check_polygon(corners: &[Vec3]) -> std::result::Result<Shape, String> {
    let n = newell(corners);
    let diameter = diameter(corners);
    let area = 0.5 * n.length();
    if !(area > 1e-12 * diameter * diameter) || area == 0.0 {
        return Err("zero-area face (its vertices are collinear or repeated): remove it".into());
    }
    let unit = n / n.length();
    let straight = straight_tolerance(corners);
    let concave = (0..corners.len()).any(|i| {
        let [a, b, c] = [i, i + 1, i + 2].map(|k| corners[k % corners.len()].as_dvec3());
        turn(a, b, c, unit) < -straight
    });
    let centre = corners.iter().map(|c| c.as_dvec3()).sum::<DVec3>() / corners.len() as f64;
    // A vertex may be off the plane by its coordinates' rounding to f32 too: a few units in the
    // last place of the largest of them, however small the face.
    let tolerance = 1e-4 * diameter + 4.0 * f32::EPSILON as f64 * magnitude(corners);
    let off = corners.iter().map(|c| (c.as_dvec3() - centre).dot(unit).abs()).fold(0.0, f64::max);
    Ok(match (concave, off > tolerance) {
        (false, false) => Shape::Planar,
        (false, true) => Shape::Warped { off },
        (true, false) => Shape::Concave { off },
        (true, true) => Shape::WarpedConcave { off },
    })
}

/// A polygon patches are made of: convex, or with the triangles that cut it ([`Patch::ears`]).
struct Piece {
    corners: Vec<Vec3>,
    ears: Option<Box<[[u8; 3]]>>,
}

// Ears index a face's corners in a byte.
const _: () = assert!(crate::obj::MAX_FACE_VERTICES <= 256);
const _: () = assert!(crate::obj::MAX_FACES == MAX_PATCHES);

impl Piece {
    fn convex(corners: Vec<Vec3>) -> Piece {
        Piece { corners, ears: None }
    }
}

/// The polygons a valid face is traced as, before `patch_size` splits the convex ones: itself,
/// or the triangles it is cut into, and a note saying what was done ([`Shape`]). A non-convex
/// face is one patch only if its vertices lie within `flat` of its plane: a ray leaving a patch
/// ignores the primitives whose first corner lies within [`PLANE_EPS`] of the scene's scale of
/// the patch's plane, and an ear's first corner may be any of the face's (a fan's triangles all
/// start at the patch's own `v0`).
fn pieces_of(
    corners: Vec<Vec3>,
    patch_size: Option<f32>,
    flat: f64,
) -> std::result::Result<(Vec<Piece>, Option<String>), String> {
    let shape = check_polygon(&corners)?;
    let triangles: Vec<[usize; 3]> = match shape {
        Shape::Planar => return Ok((vec![Piece::convex(corners)], None)),
        Shape::Warped { .. } => (1..corners.len() - 1).map(|k| [0, k, k + 1]).collect(),
        Shape::Concave { .. } | Shape::WarpedConcave { .. } => ear_clip(&corners).ok_or_else(|| {
            "self-intersecting face (its edges cross): split it into simple polygons or triangles".to_string()
        })?,
    };
    let polygons: Vec<Vec<Vec3>> = triangles.iter().map(|t| t.map(|i| corners[i]).to_vec()).collect();
    for triangle in &polygons {
        check_polygon(triangle)?;
    }
    let count = triangles.len();
    let separate = |note: String| (polygons.into_iter().map(Piece::convex).collect(), Some(note));
    Ok(match shape {
        Shape::Warped { off } => separate(format!(
            "non-planar face (a vertex is {off:.3e} off its plane): traced as its {count} fan triangles, a patch each"
        )),
        Shape::WarpedConcave { off } => separate(format!(
            "non-planar (a vertex is {off:.3e} off its plane), non-convex face: traced as the {count} triangles of its \
             ear clipping, a patch each"
        )),
        Shape::Concave { off } if off > flat => separate(format!(
            "non-convex face (a vertex is {off:.3e} off its plane, too far for one patch): traced as the {count} \
             triangles of its ear clipping, a patch each"
        )),
        Shape::Concave { .. } if patch_size.is_some_and(|size| diameter(&corners) > size as f64) => {
            separate(format!("non-convex face: split by patch_size from the {count} triangles of its ear clipping"))
        }
        Shape::Planar => unreachable!("a planar convex face returned above"),
        Shape::Concave { .. } => {
            let ears = triangles.iter().map(|t| t.map(|i| i as u8)).collect();
            let note = format!("non-convex face: one patch, traced as the {count} triangles of its ear clipping");
            (vec![Piece { corners, ears: Some(ears) }], Some(note))
        }
    })
}

/// The triangles of a simple polygon, by ear clipping along its mean normal, in a fixed order
/// (each ear as it is cut, scanning on from the vertex after the last cut); a vertex on a
/// straight line between its neighbours is dropped without a triangle. Triangles are given as
/// indices into `corners`. None if the polygon crosses itself (no ear is left to cut).
pub fn ear_clip(corners: &[Vec3]) -> Option<Vec<[usize; 3]>> {
    let points: Vec<DVec3> = corners.iter().map(|c| c.as_dvec3()).collect();
    let unit = newell(corners).normalize();
    let eps = straight_tolerance(corners);
    let turn = |a: DVec3, b: DVec3, c: DVec3| turn(a, b, c, unit);
    let mut left: Vec<usize> = (0..points.len()).collect();
    let mut triangles = Vec::new();
    let (mut at, mut misses) = (0, 0);
    while left.len() > 3 {
        if misses == left.len() {
            return None;
        }
        let n = left.len();
        let (prev, here, next) = (left[(at + n - 1) % n], left[at], left[(at + 1) % n]);
        let (a, b, c) = (points[prev], points[here], points[next]);
        let t = turn(a, b, c);
        let inside = |p: DVec3| turn(a, b, p) >= -eps && turn(b, c, p) >= -eps && turn(c, a, p) >= -eps;
        let straight = t.abs() <= eps && (b - a).dot(c - b) > 0.0;
        if straight || (t > eps && !left.iter().any(|&k| ![prev, here, next].contains(&k) && inside(points[k]))) {
            if !straight {
                triangles.push([prev, here, next]);
            }
            left.remove(at);
            misses = 0;
        } else {
            (at, misses) = (at + 1, misses + 1);
        }
        at %= left.len();
    }
    let last = (left[0], left[1], left[2]);
    let t = turn(points[last.0], points[last.1], points[last.2]);
    if t < -eps {
        return None;
    }
    if t > eps {
        triangles.push([last.0, last.1, last.2]);
    }
    (!triangles.is_empty()).then_some(triangles)
}

fn make_patch(Piece { corners: vertices, ears }: Piece, reflectance: [f32; 3], face: usize) -> Option<Patch> {
    let n = newell(&vertices);
    let area = 0.5 * n.length();
    if !(area > 0.0) {
        return None;
    }
    let normal = (n / n.length()).as_vec3();
    let offset = normal.dot(vertices[0]);
    Some(Patch { vertices, ears, normal, offset, area, reflectance, face })
}

/// Cells of `size` along an edge of `length` (at least one; saturating, never overflowing, for
/// sizes far below the length: [`cell_count`] is asked before anything is split).
fn cells(length: f32, size: f32) -> u128 {
    (((length / size).ceil() as u64).max(1)) as u128
}

/// Cells along each edge of a triangle: those of its longest edge.
fn triangle_cells(a: Vec3, b: Vec3, c: Vec3, size: f32) -> u128 {
    cells(a.distance(b).max(b.distance(c)).max(c.distance(a)), size)
}

/// The fan triangles `(v0, v_k, v_k+1)` of a larger polygon that `patch_size` splits: a vertex
/// on a straight edge next to `v0` makes one of no area, which none of its cells could be a
/// patch of and which covers nothing, so it is skipped.
fn fan_triangles(corners: &[Vec3]) -> impl Iterator<Item = usize> + '_ {
    let straight = straight_tolerance(corners);
    (1..corners.len() - 1).filter(move |&k| 2.0 * triangle_area(corners[0], corners[k], corners[k + 1]) > straight)
}

/// Splits one face into grid cells as documented at the top of this file.
fn split_face(corners: &[Vec3], patch_size: Option<f32>) -> Vec<Vec<Vec3>> {
    let Some(size) = patch_size else {
        return vec![corners.to_vec()];
    };
    match corners.len() {
        3 => split_triangle(corners[0], corners[1], corners[2], size),
        4 => split_quad(corners, size),
        _ => {
            if diameter(corners) <= size as f64 {
                return vec![corners.to_vec()];
            }
            fan_triangles(corners).flat_map(|k| split_triangle(corners[0], corners[k], corners[k + 1], size)).collect()
        }
    }
}

fn split_quad(q: &[Vec3], size: f32) -> Vec<Vec<Vec3>> {
    // Counted before splitting ([`cell_count`]): at most `MAX_PATCHES` cells.
    let (m, k) = (cells(q[0].distance(q[1]), size) as usize, cells(q[0].distance(q[3]), size) as usize);
    let at = |i: usize, j: usize| {
        let (a, b) = (i as f32 / m as f32, j as f32 / k as f32);
        lerp(lerp(q[0], q[1], a), lerp(q[3], q[2], a), b)
    };
    let mut out = Vec::with_capacity(m * k);
    for j in 0..k {
        for i in 0..m {
            out.push(vec![at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    out
}

/// `a + (b - a) s`, exactly `a` at 0 and `b` at 1, and exactly `a` along any axis where
/// `a == b`: so the cells of an axis-aligned rectangle have exact grid corners and are exact
/// parallelograms (one ray-test primitive each, `bvh::is_parallelogram`), and cells on a face's
/// edge end exactly at its corners.
fn lerp(a: Vec3, b: Vec3, s: f32) -> Vec3 {
    if s == 1.0 {
        b
    } else {
        a + (b - a) * s
    }
}

fn split_triangle(a: Vec3, b: Vec3, c: Vec3, size: f32) -> Vec<Vec<Vec3>> {
    let m = triangle_cells(a, b, c, size) as usize;
    let at = |i: usize, j: usize| a + (b - a) * (i as f32 / m as f32) + (c - a) * (j as f32 / m as f32);
    let mut out = Vec::with_capacity(m * m);
    for j in 0..m {
        for i in 0..m - j {
            out.push(vec![at(i, j), at(i + 1, j), at(i, j + 1)]);
            if i + j + 1 < m {
                out.push(vec![at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A warped quad (the left wall of the original Cornell box data, 0.8 off its plane) becomes
    /// its two fan triangles, in order, covering its area; the scene notes its line; a planar
    /// face next to it stays one patch.
    #[test]
    fn a_warped_quad_becomes_its_fan_triangles() {
        let text =
            "mtllib m.mtl\nusemtl red\nv 552.8 0 0\nv 549.6 0 559.2\nv 556 548.8 559.2\nv 556 548.8 0\nf 1 2 3 4\n\
                    v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nf 5 8 7 6\n";
        let red =
            crate::obj::Material { name: "red".into(), reflectance: Some([0.63, 0.065, 0.05]), ..Default::default() };
        let mesh =
            crate::obj::parse_obj(std::path::Path::new("box.obj"), text, &mut |_, _| Ok(vec![red.clone()])).unwrap();
        let scene = Scene::from_obj(&mesh, None).unwrap();
        assert_eq!(scene.patches.len(), 3);
        let [a, b, c, d] = [0, 1, 2, 3].map(|i| mesh.positions[i]);
        assert_eq!(scene.patches[0].vertices, vec![a, b, c]);
        assert_eq!(scene.patches[1].vertices, vec![a, c, d]);
        let fan_area = triangle_area(a, b, c) + triangle_area(a, c, d);
        assert!((scene.patches[0].area + scene.patches[1].area - fan_area).abs() < 1e-9 * fan_area);
        assert_eq!(scene.patches[2].vertices.len(), 4, "the planar face stays one patch");
        assert_eq!(scene.notes.len(), 1);
        assert!(scene.notes[0].starts_with("box.obj:7: non-planar face (a vertex is 8.0"), "{}", scene.notes[0]);
    }

    /// A planar non-convex face (an L) is one patch whose ears cover it, with a note; a
    /// `patch_size` below its diameter splits its ears instead, and one above leaves it whole; a
    /// face off its plane by more than the rays' tolerance becomes its ears, a patch each.
    #[test]
    fn a_non_convex_face_is_one_patch_if_flat_and_not_split() {
        let text = "mtllib m.mtl\nusemtl grey\nv 0 0 0\nv 0 0 2\nv 1 0 2\nv 1 0 1\nv 2 0 1\nv 2 0 0\nf 1 2 3 4 5 6\n";
        let grey = crate::obj::Material { name: "grey".into(), reflectance: Some([0.5; 3]), ..Default::default() };
        let mesh =
            crate::obj::parse_obj(std::path::Path::new("l.obj"), text, &mut |_, _| Ok(vec![grey.clone()])).unwrap();
        let whole = Scene::from_obj(&mesh, None).unwrap();
        assert_eq!(whole.patches.len(), 1);
        let l = &whole.patches[0];
        assert_eq!(l.vertices, mesh.positions, "the patch keeps the face's corners");
        assert!((l.area - 3.0).abs() < 1e-12, "area {}", l.area);
        let covered: f64 = l.triangles().map(|[a, b, c]| triangle_area(a, b, c)).sum();
        assert!((covered - 3.0).abs() < 1e-12, "its triangles cover {covered}");
        assert!(l.triangles().all(|t| newell(&t).dot(l.normal.as_dvec3()) > 0.0), "triangles turn the patch's way");
        let centroid = l.centroid();
        assert!(centroid.distance(Vec3::new(5.0 / 6.0, 0.0, 5.0 / 6.0)) < 1e-6, "centroid {centroid}");
        assert!(whole.notes[0].starts_with("l.obj:9: non-convex face: one patch"), "{}", whole.notes[0]);
        assert_eq!(Scene::from_obj(&mesh, Some(3.0)).unwrap().patches, whole.patches);
        let split = Scene::from_obj(&mesh, Some(0.5)).unwrap();
        assert!(split.patches.iter().all(|p| p.ears.is_none() && p.vertices.len() == 3));
        let area: f64 = split.patches.iter().map(|p| p.area).sum();
        assert!((area - 3.0).abs() < 1e-9, "split cells cover {area}");
        assert!(split.notes[0].contains("split by patch_size"), "{}", split.notes[0]);
        // A vertex 5e-5 off the plane is within the face's planarity tolerance, but not within
        // the rays' (1e-5 of the scene's scale): each ear becomes a patch of its own plane.
        let off = crate::obj::parse_obj(
            std::path::Path::new("l.obj"),
            &text.replace("v 1 0 1", "v 1 0.00005 1"),
            &mut |_, _| Ok(vec![grey.clone()]),
        )
        .unwrap();
        assert!(matches!(check_polygon(&off.positions), Ok(Shape::Concave { .. })));
        let ears = Scene::from_obj(&off, None).unwrap();
        assert_eq!(ears.patches.len(), 4, "{:?}", ears.notes);
        assert!(ears.patches.iter().all(|p| p.ears.is_none() && p.vertices.len() == 3));
        assert!(ears.notes[0].contains("too far for one patch"), "{}", ears.notes[0]);
    }

    /// Ear clipping cuts simple non-convex polygons (an L, an L with a vertex on a straight edge,
    /// a dart, a tilted comb of 12 teeth) into triangles that cover exactly their area, each
    /// turning the polygon's way; and refuses a polygon whose edges cross.
    #[test]
    fn ear_clipping_covers_simple_polygons() {
        let flat = |xy: &[(f32, f32)]| xy.iter().map(|&(x, z)| Vec3::new(x, 0.0, z)).collect::<Vec<_>>();
        let tilt = glam::Quat::from_axis_angle(Vec3::new(1.0, 2.0, 3.0).normalize(), 0.7);
        let mut comb = vec![(0.0, 0.0)];
        for tooth in 0..12 {
            let x = tooth as f32;
            comb.extend([(x, 3.0), (x + 0.5, 3.0), (x + 0.5, 1.0), (x + 1.0, 1.0)]);
        }
        comb.push((12.0, 0.0));
        let comb: Vec<Vec3> = flat(&comb).into_iter().map(|p| tilt * p).collect();
        let polygons = [
            flat(&[(0.0, 0.0), (0.0, 2.0), (1.0, 2.0), (1.0, 1.0), (2.0, 1.0), (2.0, 0.0)]),
            flat(&[(0.0, 0.0), (0.0, 2.0), (1.0, 2.0), (1.0, 1.0), (1.5, 1.0), (2.0, 1.0), (2.0, 0.0)]),
            flat(&[(0.0, 0.0), (1.0, 2.0), (1.0, 0.3), (2.0, 0.0)]),
            comb,
        ];
        for corners in &polygons {
            assert!(matches!(check_polygon(corners), Ok(Shape::Concave { .. })), "{corners:?}");
            let ears = ear_clip(corners).expect("a simple polygon has ears");
            let triangles: Vec<Vec<Vec3>> = ears.iter().map(|t| t.map(|i| corners[i]).to_vec()).collect();
            let normal = newell(corners).normalize();
            let area: f64 = 0.5 * newell(corners).length();
            let covered: f64 = triangles.iter().map(|t| triangle_area(t[0], t[1], t[2])).sum();
            assert!((covered - area).abs() < 1e-5 * area, "{covered} of {area}");
            for t in &triangles {
                assert!(newell(t).dot(normal) > 0.0, "a triangle turns the other way: {t:?}");
            }
        }
        assert_eq!(ear_clip(&flat(&[(0.0, 0.0), (2.0, 1.0), (2.0, 0.0), (0.0, 2.0)])), None, "a bow-tie");
    }

    /// Random faces never fail the engine's invariants: simple polygons (vertices sorted by angle
    /// around a point, with random radii: non-convex, sometimes with vertices on straight
    /// edges), in random tilted planes, always load, and their patches cover exactly their area;
    /// vertex soups (self-intersecting, off-plane) load or are refused with an error. Every
    /// patch has a positive area that its triangles cover exactly, turning its normal's way.
    #[test]
    fn random_faces_give_consistent_patches() {
        let mut state = 7u64;
        let mut unit = move || {
            state = crate::rng::splitmix64(state);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let grey = crate::obj::Material { name: "grey".into(), reflectance: Some([0.5; 3]), ..Default::default() };
        let (mut loaded, mut one_patch) = (0, 0);
        for round in 0..3000 {
            let count = 3 + (unit() * 14.0) as usize;
            let simple = round % 3 != 0;
            // Angles in order with gaps below half a turn: the polygon winds once around 0.
            let step = std::f32::consts::TAU / count as f32;
            let mut local: Vec<Vec3> = (0..count)
                .map(|i| match simple {
                    true => {
                        let angle = (i as f32 + 0.5 * unit()) * step;
                        Vec3::new(angle.cos(), 0.0, angle.sin()) * (0.2 + unit())
                    }
                    false => Vec3::new(unit(), unit() * 0.3, unit()),
                })
                .collect();
            // Every fourth vertex of a simple polygon on the straight line between its neighbours.
            for i in (3..count - 1).step_by(4).filter(|_| simple) {
                local[i] = (local[i - 1] + local[i + 1]) * 0.5;
            }
            let tilt = glam::Quat::from_axis_angle(Vec3::new(unit(), unit(), unit() + 0.1).normalize(), unit() * 3.0);
            let corners: Vec<Vec3> = local.iter().map(|&p| tilt * p + Vec3::splat(5.0)).collect();
            let mut text = String::from("mtllib m.mtl\nusemtl grey\n");
            for c in &corners {
                text += &format!("v {:?} {:?} {:?}\n", c.x, c.y, c.z);
            }
            text += &format!("f {}\n", (1..=count).map(|i| i.to_string()).collect::<Vec<_>>().join(" "));
            let mesh = crate::obj::parse_obj(std::path::Path::new("r.obj"), &text, &mut |_, _| Ok(vec![grey.clone()]))
                .unwrap();
            for patch_size in [None, Some(0.4)] {
                let scene = match Scene::from_obj(&mesh, patch_size) {
                    Ok(scene) => scene,
                    Err(e) if !simple => {
                        assert!(!e.to_string().contains('\n'));
                        continue;
                    }
                    Err(e) => panic!("a simple polygon was refused: {e}\n{text}"),
                };
                loaded += 1;
                one_patch += scene.patches.iter().filter(|p| p.ears.is_some()).count();
                for patch in &scene.patches {
                    assert!(patch.area > 0.0 && patch.area.is_finite(), "area {}", patch.area);
                    assert!((patch.normal.length() - 1.0).abs() < 1e-5);
                    let covered: f64 = patch.triangles().map(|[a, b, c]| triangle_area(a, b, c)).sum();
                    assert!((covered - patch.area).abs() <= 1e-5 * patch.area, "{covered} of {}\n{text}", patch.area);
                    for t in patch.triangles() {
                        let turn = newell(&t).dot(patch.normal.as_dvec3());
                        assert!(turn >= -1e-6 * patch.area, "a triangle turns the other way\n{text}");
                    }
                }
                if simple {
                    let total: f64 = scene.patches.iter().map(|p| p.area).sum();
                    let area = 0.5 * newell(&corners).length();
                    assert!((total - area).abs() <= 1e-4 * area, "patches cover {total} of {area}\n{text}");
                }
            }
        }
        assert!(loaded > 4000 && one_patch > 1000, "{loaded} scenes loaded, {one_patch} non-convex patches");
    }

    /// Cells of an axis-aligned rectangle are exact parallelograms on an exact grid, and the
    /// cells on its border end exactly at its corners (so neighbouring faces meet without cracks).
    #[test]
    fn rectangle_cells_are_exact_parallelograms() {
        let q =
            [Vec3::new(0.3, 1.7, 4.2), Vec3::new(5.9, 1.7, 4.2), Vec3::new(5.9, 2.9, 4.2), Vec3::new(0.3, 2.9, 4.2)];
        let cells = split_quad(&q, 0.13);
        assert_eq!(cells.len(), 44 * 10);
        for c in &cells {
            let [a, b, c2, d] = [c[0], c[1], c[2], c[3]].map(|v| v.as_dvec3());
            assert_eq!(b + d - a - c2, DVec3::ZERO, "cell {c:?} is not an exact parallelogram");
        }
        let xs: std::collections::BTreeSet<u32> = cells.iter().flatten().map(|v| v.x.to_bits()).collect();
        assert_eq!(xs.len(), 45, "one x per grid column");
        for corner in q {
            assert!(cells.iter().flatten().any(|&v| v == corner), "corner {corner} is a cell corner");
        }
    }
}
