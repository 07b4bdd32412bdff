//! The job file (TOML): what to render, validated once; every error names the file and key.
//!
//! ```toml
//! scene = "room.obj"        # Wavefront OBJ + its MTL, path relative to the job file
//! method = "reuse"          # "reuse" (the paper) or "classical"
//! paths = 100000            # N: paths shot from each light position
//! seed = 1
//! patch_size = 0.05         # optional: split larger faces into a grid of patches
//! walk = "hit_point"        # or "discrete" (re-emit from a uniform point of the hit patch)
//! sampling = "qmc"          # or "mc": plain Monte Carlo instead of scrambled Sobol' points
//! sides = "one"             # or "split": each side of a patch its own radiosity (front, back)
//! reuse_window = "auto"     # or "full", or W: mix positions within W frames (reuse only)
//! continuations = "auto"    # or 1 to 16: walks continued from each first hit (1: the paper's path)
//! [light]
//! u = [0.2, 0.0, 0.0]       # edge vectors; the light emits on the side u x v
//! v = [0.0, 0.0, 0.2]
//! power = [10.0, 10.0, 10.0]
//! positions = [[0.3, 0.95, 0.5]]           # or: path = { from = [..], to = [..], frames = 30 }
//! [camera]                  # optional
//! eye = [0.5, 0.5, -1.0]
//! look_at = [0.5, 0.5, 0.0]
//! ```

use crate::error::{InputError, Location, Result};
use crate::light::{Light, LightPose};
use crate::sides::Sides;
use glam::Vec3;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Most paths per light position a job may ask for.
pub const MAX_PATHS: u64 = 1 << 40;
/// Most light positions (frames) a job may have.
pub const MAX_FRAMES: usize = 100_000;
/// Largest image side.
pub const MAX_IMAGE_SIDE: u32 = 16_384;
/// Most walks a path may continue from its first hit (`continuations`).
pub const MAX_CONTINUATIONS: u32 = 16;

/// The estimator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// A fresh shooting random walk per frame (docs/method.md §2).
    Classical,
    /// Every path is used for every frame through the mixture weights (4).
    Reuse,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Classical => "classical",
            Method::Reuse => "reuse",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "classical" => Ok(Method::Classical),
            "reuse" => Ok(Method::Reuse),
            _ => Err(format!("unknown method `{s}`: use `reuse` or `classical`")),
        }
    }
}

/// Where a walk continues after a hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WalkMode {
    /// From the hit point itself (the paper): converges to patch means of the continuous solution.
    HitPoint,
    /// From a uniform point of the hit patch: converges to the piecewise-constant
    /// form-factor solution (docs/method.md §8, check 5).
    Discrete,
}

/// Where a path's first numbers come from (docs/method.md §7).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampling {
    /// Randomized quasi-Monte Carlo (the default): the light point and the emission direction
    /// of path `(j, p)` are point `p` of an Owen-scrambled Sobol' sequence (`qmc.rs`).
    #[default]
    Qmc,
    /// Plain Monte Carlo: every number from the path's pseudo-random stream (the bits of 0.5.0).
    Mc,
}

impl Sampling {
    pub fn name(self) -> &'static str {
        match self {
            Sampling::Qmc => "qmc",
            Sampling::Mc => "mc",
        }
    }
}

impl std::str::FromStr for Sampling {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "qmc" => Ok(Sampling::Qmc),
            "mc" => Ok(Sampling::Mc),
            _ => Err(format!("unknown sampling `{s}`: use `qmc` (quasi-Monte Carlo, the default) or `mc`")),
        }
    }
}

/// Which light positions a reuse frame mixes (docs/method.md §6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ReuseWindow {
    /// Chosen per job before the trace from a pilot of first hits (`trace/auto_window.rs`):
    /// classical, a window or full reuse, whichever is predicted most efficient.
    #[default]
    Auto,
    /// Every position (the paper's reuse).
    Full,
    /// The positions within this many frames.
    Frames(u32),
}

impl ReuseWindow {
    /// As the job file writes it: `auto`, `full` or the number of frames.
    pub fn name(self) -> String {
        match self {
            ReuseWindow::Auto => "auto".into(),
            ReuseWindow::Full => "full".into(),
            ReuseWindow::Frames(w) => w.to_string(),
        }
    }

    /// The window as a number of frames: `None` for full reuse and for `auto`, which may choose
    /// full reuse (what a bound taken before the pilot must assume).
    pub fn frames(self) -> Option<u32> {
        match self {
            ReuseWindow::Frames(w) => Some(w),
            ReuseWindow::Auto | ReuseWindow::Full => None,
        }
    }
}

/// How many walks continue from each first hit (docs/method.md §4, "Continuations").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Continuations {
    /// Chosen per job before the trace from the pilot's costs (`trace/continuations.rs`).
    #[default]
    Auto,
    /// This many, 1 to [`MAX_CONTINUATIONS`] (1: the paper's path, one walk per first hit).
    Walks(u32),
}

impl Continuations {
    /// As the job file writes it: `auto` or the number.
    pub fn name(self) -> String {
        match self {
            Continuations::Auto => "auto".into(),
            Continuations::Walks(s) => s.to_string(),
        }
    }

    /// The number of walks, if fixed (`auto` may choose up to [`MAX_CONTINUATIONS`]).
    pub fn walks(self) -> Option<u32> {
        match self {
            Continuations::Walks(s) => Some(s),
            Continuations::Auto => None,
        }
    }

    /// The value's fix, for messages.
    fn fix() -> String {
        format!("use \"auto\" or a whole number of walks from 1 to {MAX_CONTINUATIONS}")
    }

    fn of_number(s: i64) -> std::result::Result<Continuations, String> {
        match u32::try_from(s) {
            Ok(s) if (1..=MAX_CONTINUATIONS).contains(&s) => Ok(Continuations::Walks(s)),
            _ => Err(format!("{s}: {}", Continuations::fix())),
        }
    }
}

impl std::str::FromStr for Continuations {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Continuations::Auto),
            _ => match s.parse::<i64>() {
                Ok(number) => Continuations::of_number(number),
                Err(_) => Err(format!("`{s}`: {}", Continuations::fix())),
            },
        }
    }
}

/// A key that the TOML may give as a number or a name (`reuse_window`, `continuations`).
#[derive(Deserialize)]
#[serde(untagged)]
enum CountFile {
    Number(i64),
    Name(String),
    /// Anything else (a float, a table): refused by name below.
    Other(toml::Value),
}

/// How a frame is shaded in the preview images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Shading {
    Flat,
    Smooth,
}

/// A pinhole camera for the EXR/PNG frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// The eye and the point it looks at, in world coordinates as the job gives them (f64: a
    /// scene far from the world's origin is seen from its own, `Scene::origin`).
    pub eye: glam::DVec3,
    pub look_at: glam::DVec3,
    pub up: Vec3,
    pub fov_y_deg: f32,
    pub width: u32,
    pub height: u32,
    pub shading: Shading,
}

/// Command-line settings that replace the job file's.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Overrides {
    pub method: Option<Method>,
    pub paths: Option<u64>,
    pub seed: Option<u64>,
    pub sampling: Option<Sampling>,
    pub continuations: Option<Continuations>,
}

/// A validated job.
#[derive(Clone, Debug)]
pub struct Job {
    /// The job file (for messages) — may be a virtual name for embedded jobs.
    pub path: PathBuf,
    /// The `scene` key as written: the OBJ's path relative to the job file.
    pub scene: String,
    /// The OBJ file, resolved against the job file's folder.
    pub scene_path: PathBuf,
    pub method: Method,
    pub paths: u64,
    pub seed: u64,
    pub patch_size: Option<f32>,
    pub walk: WalkMode,
    pub sampling: Sampling,
    /// Which positions a reuse frame mixes: chosen (`auto`, the default), all, or a window.
    pub reuse_window: ReuseWindow,
    /// Walks continued from each first hit: chosen (`auto`, the default) or fixed.
    pub continuations: Continuations,
    /// One value per patch, or one per side (`sides.rs`).
    pub sides: Sides,
    pub light: Light,
    pub camera: Option<Camera>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JobFile {
    scene: String,
    #[serde(default = "default_method")]
    method: Method,
    paths: i64,
    #[serde(default = "default_seed")]
    seed: u64,
    patch_size: Option<f64>,
    #[serde(default = "default_walk")]
    walk: WalkMode,
    #[serde(default)]
    sampling: Sampling,
    reuse_window: Option<CountFile>,
    continuations: Option<CountFile>,
    #[serde(default)]
    sides: Sides,
    light: LightFile,
    camera: Option<CameraFile>,
}

fn default_method() -> Method {
    Method::Reuse
}
fn default_seed() -> u64 {
    1
}
fn default_walk() -> WalkMode {
    WalkMode::HitPoint
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LightFile {
    u: Vec<f64>,
    v: Vec<f64>,
    power: Vec<f64>,
    positions: Option<Vec<Vec<f64>>>,
    path: Option<PathFile>,
    /// Power per frame (replaces `power` frame by frame): a light that dims.
    powers: Option<Vec<Vec<f64>>>,
    /// A light that turns: rotated about `axis` (through its centre) from 0 at the first frame
    /// to `degrees` at the last, evenly.
    turn: Option<TurnFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TurnFile {
    axis: Vec<f64>,
    degrees: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PathFile {
    from: Vec<f64>,
    to: Vec<f64>,
    frames: i64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    eye: Vec<f64>,
    look_at: Vec<f64>,
    #[serde(default = "default_up")]
    up: Vec<f64>,
    #[serde(default = "default_fov")]
    fov_y_deg: f64,
    #[serde(default = "default_side")]
    width: i64,
    #[serde(default = "default_side")]
    height: i64,
    #[serde(default = "default_shading")]
    shading: Shading,
}

fn default_up() -> Vec<f64> {
    vec![0.0, 1.0, 0.0]
}
fn default_fov() -> f64 {
    40.0
}
fn default_side() -> i64 {
    256
}
fn default_shading() -> Shading {
    Shading::Smooth
}

impl Job {
    /// Parses job text; `path` names it in errors and anchors the scene path.
    pub fn parse(path: &Path, text: &str) -> Result<Job> {
        let file: JobFile = toml::from_str(text).map_err(|e| toml_error(path, text, &e))?;
        let key = |k: &str, m: String| InputError::key(path, k, m);
        if file.paths < 1 || file.paths as u64 > MAX_PATHS {
            return Err(key("paths", format!("{} paths: use a whole number from 1 to {MAX_PATHS}", file.paths)));
        }
        let patch_size = match file.patch_size {
            None => None,
            // Patches are split in f32: a size that rounds to 0 or infinity is no size.
            Some(size) if (size as f32).is_finite() && size as f32 > 0.0 => Some(size as f32),
            Some(size) => return Err(key("patch_size", format!("{size}: use a positive length in scene units"))),
        };
        let light = light_from_file(path, &file.light)?;
        let reuse_window = match file.reuse_window {
            None => ReuseWindow::Auto,
            Some(CountFile::Number(w)) if (0..=MAX_FRAMES as i64).contains(&w) => ReuseWindow::Frames(w as u32),
            Some(CountFile::Name(name)) if name == "auto" => ReuseWindow::Auto,
            Some(CountFile::Name(name)) if name == "full" => ReuseWindow::Full,
            Some(CountFile::Number(w)) => {
                return Err(key("reuse_window", format!("{w}: use \"auto\", \"full\" or 0 to {MAX_FRAMES} frames")))
            }
            Some(CountFile::Name(name)) => {
                return Err(key(
                    "reuse_window",
                    format!("\"{name}\": use \"auto\", \"full\" or 0 to {MAX_FRAMES} frames"),
                ))
            }
            Some(CountFile::Other(value)) => {
                return Err(key("reuse_window", format!("{value}: use \"auto\", \"full\" or 0 to {MAX_FRAMES} frames")))
            }
        };
        let continuations = match file.continuations {
            None => Continuations::Auto,
            Some(CountFile::Number(s)) => Continuations::of_number(s).map_err(|m| key("continuations", m))?,
            Some(CountFile::Name(name)) => name.parse().map_err(|m| key("continuations", m))?,
            Some(CountFile::Other(value)) => {
                return Err(key("continuations", format!("{value}: {}", Continuations::fix())))
            }
        };
        let camera = file.camera.as_ref().map(|c| camera_from_file(path, c)).transpose()?;
        if file.scene.trim().is_empty() {
            return Err(key("scene", "empty: name the OBJ file, relative to the job file".into()));
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        Ok(Job {
            path: path.to_path_buf(),
            scene_path: dir.join(&file.scene),
            scene: file.scene,
            method: file.method,
            paths: file.paths as u64,
            seed: file.seed,
            patch_size,
            walk: file.walk,
            sampling: file.sampling,
            reuse_window,
            continuations,
            sides: file.sides,
            light,
            camera,
        })
    }

    /// Applies command-line overrides, validated like the file's keys.
    pub fn apply(&mut self, overrides: &Overrides) -> std::result::Result<(), String> {
        if let Some(method) = overrides.method {
            self.method = method;
        }
        if let Some(paths) = overrides.paths {
            if paths < 1 || paths > MAX_PATHS {
                return Err(format!("--paths {paths}: use a whole number from 1 to {MAX_PATHS}"));
            }
            self.paths = paths;
        }
        if let Some(seed) = overrides.seed {
            self.seed = seed;
        }
        if let Some(sampling) = overrides.sampling {
            self.sampling = sampling;
        }
        if let Some(continuations) = overrides.continuations {
            self.continuations = continuations;
        }
        Ok(())
    }

    /// Number of frames (light positions), `n`.
    pub fn frames(&self) -> usize {
        self.light.poses.len()
    }
}

/// Turns a TOML/serde error into one line with the line number of its span.
fn toml_error(path: &Path, text: &str, error: &toml::de::Error) -> InputError {
    let message = error.message().trim().to_string();
    let fix = if message.contains("unknown field") {
        " (remove it or fix its spelling)"
    } else if message.contains("missing field") {
        " (add it)"
    } else {
        ""
    };
    let location = match error.span() {
        Some(span) => Location::Line(text[..span.start.min(text.len())].matches('\n').count() + 1),
        None => Location::File,
    };
    InputError::new(path, location, format!("{message}{fix}"))
}

/// A vector of the job: exactly three finite numbers (a fourth was once dropped without a word).
fn triple(path: &Path, key: &str, value: &[f64]) -> Result<[f64; 3]> {
    let Ok(xyz) = <[f64; 3]>::try_from(value) else {
        let count = match value.len() {
            1 => "1 number".to_string(),
            n => format!("{n} numbers"),
        };
        return Err(InputError::key(path, key, format!("got {count}: give exactly three, [x, y, z]")));
    };
    if xyz.iter().all(|c| c.is_finite() && c.abs() < 1e30) {
        Ok(xyz)
    } else {
        Err(InputError::key(path, key, format!("{value:?} is not finite: use ordinary numbers")))
    }
}

fn vec3(path: &Path, key: &str, value: &[f64]) -> Result<Vec3> {
    let [x, y, z] = triple(path, key, value)?;
    Ok(Vec3::new(x as f32, y as f32, z as f32))
}

/// A light centre: in f32 for the poses, and in f64 as written (`Light::relative_to`).
fn centre(path: &Path, key: &str, value: &[f64]) -> Result<(Vec3, glam::DVec3)> {
    Ok((vec3(path, key, value)?, glam::DVec3::from_array(triple(path, key, value)?)))
}

fn light_from_file(path: &Path, file: &LightFile) -> Result<Light> {
    let key = |k: &str, m: String| InputError::key(path, k, m);
    let u = vec3(path, "light.u", &file.u)?;
    let v = vec3(path, "light.v", &file.v)?;
    let power = vec3(path, "light.power", &file.power)?;
    if power.min_element() < 0.0 {
        return Err(key("light.power", format!("{:?} is negative: power is W per channel, >= 0", file.power)));
    }
    if !(u.cross(v).length() > 0.0) {
        return Err(key(
            "light.u",
            "u and v span no area (parallel or zero): give two non-parallel edge vectors".into(),
        ));
    }
    let centres = match (&file.positions, &file.path) {
        (Some(_), Some(_)) => return Err(key("light.path", "give either `positions` or `path`, not both".into())),
        (None, None) => {
            return Err(key(
                "light.positions",
                "missing: give `positions = [[x, y, z], ...]` or `path = { from, to, frames }`".into(),
            ))
        }
        (Some(list), None) => list
            .iter()
            .enumerate()
            .map(|(i, p)| centre(path, &format!("light.positions[{i}]"), p))
            .collect::<Result<Vec<_>>>()?,
        (None, Some(p)) => {
            if p.frames < 1 || p.frames as usize > MAX_FRAMES {
                return Err(key("light.path.frames", format!("{}: use 1 to {MAX_FRAMES} frames", p.frames)));
            }
            let ((from, exact_from), (to, exact_to)) =
                (centre(path, "light.path.from", &p.from)?, centre(path, "light.path.to", &p.to)?);
            let exact = (exact_from, exact_to);
            let n = p.frames as usize;
            let at = |k: usize| {
                if n == 1 {
                    (from, exact.0)
                } else {
                    (from.lerp(to, k as f32 / (n - 1) as f32), exact.0.lerp(exact.1, k as f64 / (n - 1) as f64))
                }
            };
            (0..n).map(at).collect()
        }
    };
    if centres.is_empty() {
        return Err(key("light.positions", "zero frames: give at least one position".into()));
    }
    if centres.len() > MAX_FRAMES {
        return Err(key("light.positions", format!("{} frames: at most {MAX_FRAMES}", centres.len())));
    }
    let n = centres.len();
    let powers = match &file.powers {
        None => vec![power; n],
        Some(list) if list.len() == n => list
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let p = vec3(path, &format!("light.powers[{k}]"), p)?;
                if p.min_element() < 0.0 {
                    return Err(key(&format!("light.powers[{k}]"), "is negative: power is W per channel, >= 0".into()));
                }
                Ok(p)
            })
            .collect::<Result<Vec<_>>>()?,
        Some(list) => {
            return Err(key("light.powers", format!("{} entries for {n} frames: give one per frame", list.len())))
        }
    };
    let turn = match &file.turn {
        None => None,
        Some(t) => {
            let axis = vec3(path, "light.turn.axis", &t.axis)?;
            if !(axis.length() > 0.0) || !t.degrees.is_finite() {
                return Err(key("light.turn", "give a non-zero `axis` and a finite `degrees`".into()));
            }
            Some((axis.as_dvec3().normalize(), t.degrees.to_radians()))
        }
    };
    let (centres, exact_centres): (Vec<Vec3>, Vec<glam::DVec3>) = centres.into_iter().unzip();
    let poses = centres
        .into_iter()
        .zip(powers)
        .enumerate()
        .map(|(k, (centre, power))| {
            let (u, v) = match turn {
                None => (u, v),
                Some((axis, radians)) => {
                    let angle = if n == 1 { 0.0 } else { radians * k as f64 / (n - 1) as f64 };
                    let rotation = glam::DQuat::from_axis_angle(axis, angle);
                    ((rotation * u.as_dvec3()).as_vec3(), (rotation * v.as_dvec3()).as_vec3())
                }
            };
            LightPose::new(centre, u, v, power)
        })
        .collect();
    Ok(Light::with_exact_centres(poses, exact_centres))
}

fn camera_from_file(path: &Path, file: &CameraFile) -> Result<Camera> {
    let key = |k: &str, m: String| InputError::key(path, k, m);
    let (eye, look_at) = (vec3(path, "camera.eye", &file.eye)?, vec3(path, "camera.look_at", &file.look_at)?);
    let up = vec3(path, "camera.up", &file.up)?;
    let forward = look_at - eye;
    if !(forward.length() > 0.0) {
        return Err(key("camera.look_at", "equals camera.eye: look at a point away from the eye".into()));
    }
    if !(forward.normalize().cross(up).length() > 1e-4) {
        return Err(key("camera.up", "is parallel to the view direction (or zero): give another up vector".into()));
    }
    if !(file.fov_y_deg > 0.0 && file.fov_y_deg < 179.0) {
        return Err(key("camera.fov_y_deg", format!("{}: use an angle between 0 and 179 degrees", file.fov_y_deg)));
    }
    let side = |k: &str, s: i64| {
        if s >= 1 && s <= MAX_IMAGE_SIDE as i64 {
            Ok(s as u32)
        } else {
            Err(key(k, format!("{s}: use 1 to {MAX_IMAGE_SIDE} pixels")))
        }
    };
    Ok(Camera {
        eye: glam::DVec3::from_array(triple(path, "camera.eye", &file.eye)?),
        look_at: glam::DVec3::from_array(triple(path, "camera.look_at", &file.look_at)?),
        up,
        fov_y_deg: file.fov_y_deg as f32,
        width: side("camera.width", file.width)?,
        height: side("camera.height", file.height)?,
        shading: file.shading,
    })
}
