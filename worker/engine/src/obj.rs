//! A strict Wavefront OBJ + MTL reader for radiosity scenes.
//!
//! relight needs only positions, polygonal faces and a diffuse reflectance per face, and it
//! must name the exact line of any problem, so it reads the format itself rather than through a
//! general mesh loader. Statements read: `v`, `f`, `usemtl`, `mtllib`; ignored: `vn`, `vt`, `vp`,
//! `o`, `g`, `s`, `l`, `p`. MTL: `newmtl`, `Kd`; the other material statements are skipped, and a
//! file with statements of no material library is refused.

use crate::error::{InputError, Result};
use crate::files;
use glam::{DVec3, Vec3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Upper bounds that keep a hostile file from exhausting memory.
pub const MAX_VERTICES: usize = 50_000_000;
pub const MAX_FACE_VERTICES: usize = 256;
/// Each face is at least one patch, so an OBJ of more faces than a scene's patches
/// (`scene::MAX_PATCHES`, which scene.rs checks is this) could never render.
pub const MAX_FACES: usize = 20_000_000;

/// A diffuse material: its MTL name and its reflectance `Kd` (each channel in `[0, 1)`), or
/// None where the MTL gives it no `Kd` (it is then black, and the scene says so).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Material {
    pub name: String,
    pub reflectance: Option<[f32; 3]>,
    /// What its MTL asks for that relight does not do, for the scene's notes: an emission
    /// (`Ke` above zero) or a diffuse texture (`map_Kd`).
    pub ignored: Vec<&'static str>,
}

/// One `f` statement: 0-based vertex indices, its material and where it was read.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjFace {
    pub vertices: Vec<usize>,
    pub material: usize,
    pub line: usize,
}

/// The parsed contents of an OBJ file and the MTL files it names.
#[derive(Clone, Debug, Default)]
pub struct ObjMesh {
    pub path: PathBuf,
    /// The vertices, each coordinate parsed as an f32 (directly, not rounded from `exact`,
    /// whose double rounding could differ: scenes near the origin keep their bits).
    pub positions: Vec<Vec3>,
    /// The same vertices parsed as f64: what a scene far from the world's origin measures from
    /// an origin of its own ([`crate::scene::Scene::origin`]) before rounding to f32.
    pub exact: Vec<DVec3>,
    pub faces: Vec<ObjFace>,
    pub materials: Vec<Material>,
    /// The free-form geometry statements skipped: relight traces polygons only.
    pub free_form: Skipped,
}

/// Statements skipped: how many, the first one's line, and their keywords.
#[derive(Clone, Debug, Default)]
pub struct Skipped {
    pub statements: usize,
    pub first_line: usize,
    pub keywords: Vec<String>,
}

/// Statements that only affect display or other renderers: skipped without a word.
const DISPLAY_STATEMENTS: [&str; 19] = [
    "vn",
    "vt",
    "vp",
    "o",
    "g",
    "s",
    "l",
    "p",
    "mg",
    "usemap",
    "maplib",
    "lod",
    "bevel",
    "c_interp",
    "d_interp",
    "shadow_obj",
    "trace_obj",
    "ctech",
    "stech",
];

/// Free-form curve and surface statements: geometry relight does not trace, skipped with a note.
const FREE_FORM_STATEMENTS: [&str; 14] =
    ["cstype", "deg", "bmat", "step", "curv", "curv2", "surf", "parm", "trim", "hole", "scrv", "sp", "end", "con"];

/// Reads a whole UTF-8 text file (a job, at most [`files::MAX_JOB_BYTES`]), mapping I/O
/// failures to a one-line error. A leading byte-order mark, which Windows editors write, is dropped.
pub fn read_text(path: &Path) -> Result<String> {
    let bytes = files::read_capped(path, files::MAX_JOB_BYTES, "job file")?;
    let text = String::from_utf8(bytes).map_err(|e| {
        InputError::file(path, format!("not UTF-8 text (byte {}): save it as UTF-8", e.utf8_error().valid_up_to()))
    })?;
    Ok(without_bom(&text).to_string())
}

/// Reads a whole OBJ or MTL file as text (at most `cap` bytes; `what` names it in errors).
/// Exporters still write Latin-1 or other 8-bit text (in comments, or in names, which OBJ and
/// MTL then spell alike), so bytes that are not UTF-8 become U+FFFD instead of an error: the
/// statements relight reads are ASCII.
pub fn read_scene_text(path: &Path, cap: u64, what: &str) -> Result<String> {
    let bytes = files::read_capped(path, cap, what)?;
    let mut text = match String::from_utf8(bytes) {
        Ok(text) => text,
        Err(e) => String::from_utf8_lossy(e.as_bytes()).into_owned(),
    };
    if text.starts_with('\u{feff}') {
        text.drain(..'\u{feff}'.len_utf8());
    }
    Ok(text)
}

fn without_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

/// Parses OBJ text. `load_mtl(name, line)` resolves each `mtllib`.
pub fn parse_obj(
    path: &Path,
    text: &str,
    load_mtl: &mut dyn FnMut(&str, usize) -> Result<Vec<Material>>,
) -> Result<ObjMesh> {
    let mut mesh = ObjMesh { path: path.to_path_buf(), ..Default::default() };
    let mut by_name: HashMap<String, usize> = HashMap::new();
    let mut current: Option<usize> = None;
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        let err = |msg: String| InputError::line(path, line, msg);
        let content = raw.split('#').next().unwrap_or("").trim();
        let mut words = content.split_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        match keyword {
            "v" => {
                if mesh.positions.len() >= MAX_VERTICES {
                    return Err(err(format!("more than {MAX_VERTICES} vertices")));
                }
                let (position, exact) = parse_vertex(words).map_err(err)?;
                mesh.positions.push(position);
                mesh.exact.push(exact);
            }
            "f" => {
                let Some(material) = current else {
                    return Err(err(
                        "face before any `usemtl`: add `usemtl NAME` (a material of the MTL) above it".into()
                    ));
                };
                // Each face is at least one patch: more could never render, and would only fill memory.
                if mesh.faces.len() >= MAX_FACES {
                    return Err(err(format!("more than {MAX_FACES} faces: use a simpler scene")));
                }
                let vertices = parse_face(words, mesh.positions.len()).map_err(err)?;
                mesh.faces.push(ObjFace { vertices, material, line });
            }
            "usemtl" => {
                let name = rest_of_line(content, keyword);
                current = Some(*by_name.get(name).ok_or_else(|| {
                    err(format!(
                        "unknown material `{name}`: define it with `newmtl {name}` in the MTL named by `mtllib`"
                    ))
                })?);
            }
            "mtllib" => {
                let name = rest_of_line(content, keyword);
                if name.is_empty() {
                    return Err(err("`mtllib` without a file name".into()));
                }
                for material in load_libraries(name, line, load_mtl)? {
                    by_name.insert(material.name.clone(), mesh.materials.len());
                    mesh.materials.push(material);
                }
            }
            display if DISPLAY_STATEMENTS.contains(&display) => {}
            free_form if FREE_FORM_STATEMENTS.contains(&free_form) => {
                let skipped = &mut mesh.free_form;
                if skipped.statements == 0 {
                    skipped.first_line = line;
                }
                skipped.statements += 1;
                if !skipped.keywords.iter().any(|k| k == free_form) {
                    skipped.keywords.push(free_form.to_string());
                }
            }
            other => {
                return Err(err(format!(
                    "unknown OBJ statement `{other}`: relight reads v, f, usemtl and mtllib (and skips vn, vt, o, g, s \
                     and the other display statements)"
                )))
            }
        }
    }
    if mesh.faces.is_empty() {
        return Err(InputError::file(path, "the OBJ has no faces (`f` lines): a scene needs at least one patch"));
    }
    Ok(mesh)
}

/// The materials of an `mtllib` statement: the file its whole rest names (a name may hold
/// spaces), or else, as the format allows, each of the several files it lists; the first
/// error is the one reported.
fn load_libraries(
    names: &str,
    line: usize,
    load_mtl: &mut dyn FnMut(&str, usize) -> Result<Vec<Material>>,
) -> Result<Vec<Material>> {
    let whole = load_mtl(names, line);
    let several: Vec<&str> = names.split_whitespace().collect();
    if whole.is_ok() || several.len() < 2 {
        return whole;
    }
    let mut materials = Vec::new();
    for name in several {
        materials.extend(load_mtl(name, line).map_err(|_| whole.clone().unwrap_err())?);
    }
    Ok(materials)
}

fn rest_of_line<'a>(content: &'a str, keyword: &str) -> &'a str {
    content[keyword.len()..].trim()
}

/// A vertex's coordinates as f32 and as f64.
fn parse_vertex<'a>(mut words: impl Iterator<Item = &'a str>) -> std::result::Result<(Vec3, DVec3), String> {
    let (mut xyz, mut exact) = ([0.0f32; 3], [0.0f64; 3]);
    for axis in 0..3 {
        let word = words.next().ok_or_else(|| format!("vertex needs 3 coordinates, found {axis}"))?;
        xyz[axis] = parse_finite(word).map_err(|m| format!("vertex coordinate {}: {m}", axis + 1))?;
        // A finite f32 is a finite f64.
        exact[axis] = word.parse().expect("a number as f32 is one as f64");
    }
    // An optional 4th component (w) is allowed by the format; colours after it are not ours.
    Ok((Vec3::from_array(xyz), DVec3::from_array(exact)))
}

/// Parses a finite decimal number; NaN and infinities are rejected.
pub fn parse_finite(word: &str) -> std::result::Result<f32, String> {
    let value: f32 = word.parse().map_err(|_| format!("`{word}` is not a number"))?;
    if value.is_finite() {
        Ok(value)
    } else {
        Err(format!("`{word}` is not finite: use an ordinary number"))
    }
}

fn parse_face<'a>(
    words: impl Iterator<Item = &'a str>,
    vertex_count: usize,
) -> std::result::Result<Vec<usize>, String> {
    let mut indices = Vec::new();
    for word in words {
        if indices.len() == MAX_FACE_VERTICES {
            return Err(format!("face has more than {MAX_FACE_VERTICES} vertices: split it into smaller polygons"));
        }
        let first = word.split('/').next().unwrap_or("");
        let raw: i64 = first.parse().map_err(|_| format!("face vertex `{word}` is not an index"))?;
        let resolved = if raw > 0 {
            raw - 1
        } else if raw < 0 {
            vertex_count as i64 + raw
        } else {
            return Err("face vertex index 0: OBJ indices start at 1".into());
        };
        if resolved < 0 || resolved >= vertex_count as i64 {
            return Err(format!("face vertex {raw} does not exist ({vertex_count} vertices defined above this line)"));
        }
        indices.push(resolved as usize);
    }
    if indices.len() < 3 {
        return Err(format!("face has {} vertices: a patch needs at least 3", indices.len()));
    }
    Ok(indices)
}

/// MTL statements skipped (matched without regard to case, as exporters vary it): the format's
/// other colours, exponents, transparency and illumination model, its bump and reflection maps,
/// and the PBR extension. Any `map_...` texture statement is skipped too (`map_Kd` with a note).
const MTL_SKIPPED: [&str; 24] = [
    "Ka",
    "Ks",
    "Ke",
    "Km",
    "Tf",
    "Tr",
    "d",
    "Ns",
    "Ni",
    "Nv",
    "illum",
    "sharpness",
    "bump",
    "disp",
    "decal",
    "refl",
    "norm",
    "Pr",
    "Pm",
    "Ps",
    "Pc",
    "Pcr",
    "aniso",
    "anisor",
];

/// OBJ statements: in an MTL file they mean `mtllib` names something else (often the OBJ itself).
const OBJ_ONLY: [&str; 6] = ["v", "f", "usemtl", "mtllib", "vt", "vn"];

/// Parses MTL text: `newmtl NAME` then `Kd r g b` (or one grey value); the other material
/// statements (`MTL_SKIPPED`, `map_...`) are skipped. A file with an OBJ statement, any other
/// statement, or statements but no `newmtl` is not a material library and is refused, naming
/// the line (it was read as one without complaint, giving black materials or none).
pub fn parse_mtl(path: &Path, text: &str) -> Result<Vec<Material>> {
    let mut materials: Vec<Material> = Vec::new();
    let mut first_statement = None;
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        let err = |msg: String| InputError::line(path, line, msg);
        let content = raw.split('#').next().unwrap_or("").trim();
        let mut words = content.split_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        first_statement.get_or_insert(line);
        match keyword {
            "newmtl" => {
                let name = rest_of_line(content, "newmtl");
                if name.is_empty() {
                    return Err(err("`newmtl` without a name".into()));
                }
                materials.push(Material { name: name.to_string(), ..Material::default() });
            }
            "Kd" => {
                let material = materials.last_mut().ok_or_else(|| err("`Kd` before any `newmtl`".into()))?;
                material.reflectance = Some(parse_reflectance(words).map_err(err)?);
            }
            // Ke 0 0 0 is many exporters' default: only an emission above zero is worth a note.
            "Ke" if words.any(|w| w.parse::<f32>().is_ok_and(|v| v > 0.0)) => {
                ignore(&mut materials, "its `Ke` emission is ignored (the job's [light] is relight's only emitter)")
            }
            "map_Kd" => ignore(&mut materials, "its `map_Kd` texture is ignored (relight uses `Kd` alone)"),
            skipped if is_skipped_mtl_statement(skipped) => {}
            obj if OBJ_ONLY.contains(&obj) || DISPLAY_STATEMENTS.contains(&obj) => {
                return Err(err(format!(
                    "`{obj}` is an OBJ statement: this is not a material library (does `mtllib` name the OBJ itself?)"
                )))
            }
            other => {
                return Err(err(format!(
                "unknown MTL statement `{}`: relight reads newmtl and Kd and skips Ka, Ks, Ns, d, illum, map_... and \
                     the other material statements; is this file a material library?",
                other.chars().take(40).collect::<String>()
            )))
            }
        }
    }
    match first_statement {
        Some(line) if materials.is_empty() => Err(InputError::line(
            path,
            line,
            "a material library without `newmtl`: each material starts with `newmtl NAME`".to_string(),
        )),
        _ => Ok(materials),
    }
}

fn is_skipped_mtl_statement(keyword: &str) -> bool {
    let texture = keyword.get(..4).is_some_and(|prefix| prefix.eq_ignore_ascii_case("map_"));
    texture || MTL_SKIPPED.iter().any(|s| s.eq_ignore_ascii_case(keyword))
}

/// Notes on the material being read (the last one) something its MTL asks for in vain.
fn ignore(materials: &mut [Material], what: &'static str) {
    if let Some(material) = materials.last_mut() {
        material.ignored.push(what);
    }
}

fn parse_reflectance<'a>(words: impl Iterator<Item = &'a str>) -> std::result::Result<[f32; 3], String> {
    let values: Vec<f32> =
        words.map(parse_finite).collect::<std::result::Result<_, _>>().map_err(|m| format!("Kd: {m}"))?;
    let rgb = match values.as_slice() {
        [grey] => [*grey; 3],
        [r, g, b] => [*r, *g, *b],
        other => return Err(format!("Kd needs 3 values (r g b), found {}", other.len())),
    };
    check_reflectance(rgb)?;
    Ok(rgb)
}

/// A reflectance must lie in `[0, 1)` per channel: `rho >= 1` has no finite solution in a closed
/// room (docs/method.md §6).
pub fn check_reflectance(rgb: [f32; 3]) -> std::result::Result<(), String> {
    for value in rgb {
        if !(0.0..1.0).contains(&value) {
            return Err(format!(
                "reflectance {value} is outside [0, 1): use a value below 1 (rho >= 1 has no finite radiosity) and not negative"
            ));
        }
    }
    Ok(())
}
