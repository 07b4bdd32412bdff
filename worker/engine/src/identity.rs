//! A run's identity: every input that changes an output bit of the sum, as a canonical list of
//! `key = value` lines that people can read. Two runs of equal identity trace the same bits
//! for every path id, so a checkpoint is resumed only by a run of its own identity, and a
//! worker traces only for a coordinator whose job it resolves to the same identity.
//!
//! It is made from the job *after* the command line's overrides (`--seed`, `--method`,
//! `--paths`, and whatever is added): the checkpoint's key once covered the job files and not
//! the flags, and `serve --resume --seed 8` summed a seed-7 checkpoint with seed-8 paths. Every
//! field of [`Job`] and [`LightPose`] is destructured here without `..`, so a field added to
//! either does not compile until it is put into the identity or said not to change the sum.
//! The camera is in it too: frames' pictures are drawn as the frames are final, so a checkpoint
//! resumed with another camera would mix pictures of two cameras in one animation.

use crate::bundle::Bundle;
use crate::job::{Camera, Job, Shading, WalkMode};
use crate::light::{Light, LightPose};
use sha2::{Digest, Sha256};

/// Most bytes of an identity's text read back (a checkpoint's header).
pub const MAX_IDENTITY_BYTES: usize = 1 << 20;

/// The identity: `(key, value)` in a fixed order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Identity {
    pub entries: Vec<(String, String)>,
}

/// Where two identities first differ: the key, and its value in each.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Difference {
    pub key: String,
    pub written: String,
    pub this: String,
}

/// The first 16 hex digits of a SHA-256: enough to tell inputs apart, short enough to read.
fn short_hash(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().take(8).map(|b| format!("{b:02x}")).collect()
}

impl Identity {
    /// The identity of `job` (parsed from `bundle`, with its overrides applied).
    pub fn of(bundle: &Bundle, job: &Job) -> Identity {
        // Every field, by name: a new one must be placed here to compile.
        let Job {
            // Names for messages, and where the files were found: the bits are in the texts.
            path: _,
            scene_path: _,
            camera,
            scene,
            method,
            paths,
            seed,
            patch_size,
            walk,
            sampling,
            reuse_window,
            continuations,
            sides,
            light,
        } = job;
        // What the estimator reads: each from a field above (a new setting must be one).
        let crate::trace::Settings {
            method: _,
            paths: _,
            seed: _,
            walk: _,
            sampling: _,
            window: _,
            auto_window: _,
            sides: _,
            continuations: _,
            auto_continuations: _,
        } = job.settings();
        let mut entries = vec![("engine".to_string(), crate::ENGINE_VERSION.to_string())];
        let mut add = |key: &str, value: String| entries.push((key.to_string(), value));
        add("scene", scene.clone());
        for (name, text) in &bundle.files {
            add(&format!("file {name}"), format!("sha256 {}", short_hash(text.as_bytes())));
        }
        add("method", method.name().to_string());
        add("paths", paths.to_string());
        add("seed", seed.to_string());
        add("patch_size", patch_size.map_or("none".to_string(), |s| format!("{s:?}")));
        add("walk", walk_name(*walk).to_string());
        add("sampling", sampling.name().to_string());
        add("reuse_window", reuse_window.name());
        add("continuations", continuations.name());
        add("sides", sides.name().to_string());
        add("light", light_identity(light));
        add("camera", camera.as_ref().map_or("none".to_string(), camera_identity));
        Identity { entries }
    }

    /// One `key = value` line per entry.
    pub fn to_text(&self) -> String {
        self.entries.iter().map(|(k, v)| format!("{k} = {v}\n")).collect()
    }

    /// Reads [`Identity::to_text`] back.
    pub fn parse(text: &str) -> Result<Identity, String> {
        if text.len() > MAX_IDENTITY_BYTES {
            return Err(format!("an identity of {} bytes (at most {MAX_IDENTITY_BYTES})", text.len()));
        }
        let entries = text
            .lines()
            .map(|line| match line.split_once(" = ") {
                Some((k, v)) if !k.is_empty() => Ok((k.to_string(), v.to_string())),
                _ => Err(format!("a malformed identity line `{}`", line.chars().take(60).collect::<String>())),
            })
            .collect::<Result<_, _>>()?;
        Ok(Identity { entries })
    }

    /// The value of `key`, if the identity has it.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.entries.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    /// The first key (in this identity's order, then the other's) whose values differ, a key
    /// missing on one side reading `(none)`.
    pub fn first_difference(&self, written: &Identity) -> Option<Difference> {
        let keys = self.entries.iter().chain(&written.entries).map(|(k, _)| k.as_str());
        keys.map(|key| Difference {
            key: key.to_string(),
            written: written.get(key).unwrap_or("(none)").to_string(),
            this: self.get(key).unwrap_or("(none)").to_string(),
        })
        .find(|d| d.written != d.this)
    }
}

fn walk_name(walk: WalkMode) -> &'static str {
    match walk {
        WalkMode::HitPoint => "hit_point",
        WalkMode::Discrete => "discrete",
    }
}

/// The light's frames and a hash of every bit of every pose and exact centre.
/// The camera's every field, exactly (`{:?}` of a float reads back to its bits).
fn camera_identity(camera: &Camera) -> String {
    let Camera { eye, look_at, up, fov_y_deg, width, height, shading } = camera;
    let shading = match shading {
        Shading::Flat => "flat",
        Shading::Smooth => "smooth",
    };
    format!(
        "eye {:?} look_at {:?} up {:?} fov_y_deg {fov_y_deg:?} {width} x {height} {shading}",
        eye.to_array(),
        look_at.to_array(),
        up.to_array()
    )
}

fn light_identity(light: &Light) -> String {
    let Light { poses, exact_centres } = light;
    let mut bits = Vec::with_capacity(poses.len() * 72);
    for pose in poses {
        let LightPose { centre, u, v, normal, area, power } = pose;
        for vector in [centre, u, v, normal, power] {
            vector.to_array().iter().for_each(|c| bits.extend(c.to_bits().to_le_bytes()));
        }
        bits.extend(area.to_bits().to_le_bytes());
    }
    for centre in exact_centres {
        centre.to_array().iter().for_each(|c| bits.extend(c.to_bits().to_le_bytes()));
    }
    format!("{} poses, sha256 {}", poses.len(), short_hash(&bits))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn bundle(job: &str) -> Bundle {
        let files = BTreeMap::from([("room.obj".to_string(), "v 0 0 0".to_string())]);
        Bundle { job_path: "job.toml".into(), job_text: job.to_string(), files }
    }

    const JOB: &str = "scene = \"room.obj\"\npaths = 10\nseed = 7\n[light]\nu = [0.2, 0, 0]\nv = [0, 0, 0.2]\n\
                       power = [1, 1, 1]\npositions = [[0, 0, 0], [1, 0, 0]]\n";

    fn identity(job: &str) -> Identity {
        let b = bundle(job);
        Identity::of(&b, &b.job().unwrap())
    }

    /// Every key that changes the sum's bits changes the identity, and the difference names
    /// it with both values (the camera too: pictures are drawn as frames are final).
    #[test]
    fn every_bits_changing_key_changes_the_identity() {
        let base = identity(JOB);
        assert_eq!(Identity::parse(&base.to_text()).unwrap(), base, "the text reads back");
        let changes = [
            ("seed = 7", "seed = 8", "seed", "7", "8"),
            ("paths = 10", "paths = 11", "paths", "10", "11"),
            ("seed = 7", "seed = 7\nmethod = \"classical\"", "method", "reuse", "classical"),
            ("seed = 7", "seed = 7\nwalk = \"discrete\"", "walk", "hit_point", "discrete"),
            ("seed = 7", "seed = 7\nsampling = \"mc\"", "sampling", "qmc", "mc"),
            ("seed = 7", "seed = 7\ncontinuations = 3", "continuations", "auto", "3"),
            ("seed = 7", "seed = 7\nreuse_window = 1", "reuse_window", "auto", "1"),
            ("seed = 7", "seed = 7\nreuse_window = \"full\"", "reuse_window", "auto", "full"),
            ("seed = 7", "seed = 7\npatch_size = 0.5", "patch_size", "none", "0.5"),
            ("scene = \"room.obj\"", "scene = \"./room.obj\"", "scene", "room.obj", "./room.obj"),
        ];
        for (from, to, key, written, this) in changes {
            let other = identity(&JOB.replace(from, to));
            let d = other.first_difference(&base).unwrap_or_else(|| panic!("{key} is not in the identity"));
            assert_eq!((d.key.as_str(), d.written.as_str(), d.this.as_str()), (key, written, this));
        }
        for (from, to) in [("power = [1, 1, 1]", "power = [1, 2, 1]"), ("[1, 0, 0]]", "[1, 0, 1e-6]]")] {
            let d = identity(&JOB.replace(from, to)).first_difference(&base).expect("the light is in the identity");
            assert_eq!(d.key, "light");
        }
        let mut overridden = bundle(JOB).job().unwrap();
        let overrides = crate::job::Overrides {
            seed: Some(8),
            method: Some(crate::Method::Classical),
            paths: None,
            sampling: Some(crate::Sampling::Mc),
            continuations: Some(crate::Continuations::Walks(2)),
        };
        overridden.apply(&overrides).unwrap();
        let d = Identity::of(&bundle(JOB), &overridden).first_difference(&base).expect("flags are in the identity");
        assert_eq!((d.key.as_str(), d.written.as_str(), d.this.as_str()), ("method", "reuse", "classical"));
        let camera = format!("{JOB}[camera]\neye = [0, 0, -1]\nlook_at = [0, 0, 0]\n");
        let d = identity(&camera).first_difference(&base).expect("the camera is in the identity");
        assert_eq!((d.key.as_str(), d.written.as_str()), ("camera", "none"));
        let wider = identity(&camera.replace("look_at", "fov_y_deg = 50.0\nlook_at"));
        assert_eq!(wider.first_difference(&identity(&camera)).map(|d| d.key), Some("camera".into()));
        let mut other_scene = bundle(JOB);
        other_scene.files.insert("room.obj".into(), "v 0 0 1".into());
        let d = Identity::of(&other_scene, &other_scene.job().unwrap()).first_difference(&base).unwrap();
        assert_eq!(d.key, "file room.obj");
    }
}
