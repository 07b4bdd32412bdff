//! Bad input: one clear line naming the file and the line or key, exit code 2, no panic — a
//! test per case, through the real binary. Plus a mutation fuzz of the parsers in-process.

use relight_tests::*;
use std::path::PathBuf;
use std::process::Command;

const GOOD_JOB: &str = "scene = \"room.obj\"\nmethod = \"reuse\"\npaths = 10\nseed = 1\n[light]\nu = [0.2, 0.0, 0.0]\nv = [0.0, 0.0, 0.2]\npower = [10.0, 10.0, 10.0]\npositions = [[0.5, 0.9, 0.5]]\n";
const GOOD_OBJ: &str = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nf 1 4 3 2\n";
const GOOD_MTL: &str = "newmtl white\nKd 0.5 0.5 0.5\n";

struct Case {
    dir: PathBuf,
}

impl Case {
    fn new(name: &str, job: &str, obj: &str, mtl: &str) -> Case {
        let dir = relight_tests::scratch_dir(&format!("bad-{name}"));
        for (file, text) in [("job.toml", job), ("room.obj", obj), ("room.mtl", mtl)] {
            std::fs::write(dir.join(file), text).unwrap();
        }
        Case { dir }
    }

    /// Runs `relight render` and checks: exit 2, exactly one stderr line, no panic, and that
    /// the line contains every `needle`.
    fn expect_error(&self, needles: &[&str]) {
        self.expect_error_with(&[], needles)
    }

    /// Runs `relight render JOB FLAGS` within [`TIME_LIMIT`] and [`MEMORY_LIMIT`] (an input that
    /// would take the machine down fails the test instead) and checks the refusal as above.
    fn expect_error_with(&self, flags: &[&str], needles: &[&str]) {
        let mut command = Command::new(binary("relight"));
        command
            .args(["render", self.dir.join("job.toml").to_str().unwrap(), "--quiet", "--out"])
            .arg(self.dir.join("out"))
            .args(flags);
        expect_refusal(&mut command, needles);
    }
}

/// Seconds and bytes of address space a bad input may cost before it is refused.
const TIME_LIMIT: u64 = 60;
const MEMORY_LIMIT: u64 = 4 << 30;

/// Runs `command` bounded and checks: exit 2, exactly one stderr line, no panic, and that the
/// line contains every `needle`.
fn expect_refusal(command: &mut Command, needles: &[&str]) {
    let run = run_bounded(command, TIME_LIMIT, MEMORY_LIMIT);
    let stderr = &run.stderr;
    assert!(!run.timed_out, "still running after {TIME_LIMIT} s for {needles:?}; stderr: {stderr}");
    assert_eq!(run.code, Some(2), "exit code for {needles:?}; stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "not one line: {stderr}");
    for needle in needles {
        assert!(stderr.contains(needle), "`{needle}` missing from: {stderr}");
    }
}

impl Case {
    /// Runs `relight render --json`, checks that it succeeds, and returns its stderr and summary.
    fn render(&self) -> (String, serde_json::Value) {
        let output = Command::new(binary("relight"))
            .args(["render", self.dir.join("job.toml").to_str().unwrap(), "--quiet", "--json", "--out"])
            .arg(self.dir.join("out"))
            .output()
            .expect("run relight (built by `cargo test --workspace`)");
        let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
        assert!(output.status.success(), "{stderr}");
        (stderr, serde_json::from_slice(&output.stdout).unwrap())
    }

    /// The render succeeds, warns with every one of `needles` on stderr and in run.json's
    /// warnings, and has `patches` patches.
    fn expect_warning(&self, needles: &[&str], patches: u64) {
        let (stderr, summary) = self.render();
        let warning = summary["warnings"][0].as_str().unwrap_or_default();
        for needle in needles {
            assert!(stderr.contains(needle) && warning.contains(needle), "`{needle}` missing from: {stderr}");
        }
        assert_eq!(summary["patches"], patches, "patches");
    }
}

impl Drop for Case {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn job_with(from: &str, to: &str) -> String {
    assert!(GOOD_JOB.contains(from), "test setup: `{from}` not in the job");
    GOOD_JOB.replace(from, to)
}

#[test]
fn the_good_case_renders() {
    let case = Case::new("good", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    let status = Command::new(binary("relight"))
        .args(["render", case.dir.join("job.toml").to_str().unwrap(), "--quiet", "--out"])
        .arg(case.dir.join("out"))
        .status()
        .unwrap();
    assert!(status.success());
}

#[test]
fn patches_writes_the_good_case_and_refuses_a_bad_one_in_one_line() {
    let case = Case::new("patches", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    let out = case.dir.join("patches.json");
    let patches = |job: &str| {
        let mut command = Command::new(binary("relight"));
        command.args(["patches", case.dir.join(job).to_str().unwrap(), "--out"]).arg(&out);
        command
    };
    assert!(patches("job.toml").status().unwrap().success());
    let written: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(written["sides"], "one");
    assert_eq!(written["patches"].as_array().unwrap().len(), 1);
    assert_eq!(written["light"].as_array().unwrap().len(), 1);
    std::fs::write(case.dir.join("room.obj"), GOOD_OBJ.replace("f 1 4 3 2", "f 1 4 3 9")).unwrap();
    expect_refusal(&mut patches("job.toml"), &["room.obj:7:", "does not exist"]);
}

#[test]
fn missing_job_file() {
    let case = Case::new("nojob", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    std::fs::remove_file(case.dir.join("job.toml")).unwrap();
    case.expect_error(&["job.toml", "cannot read"]);
}

#[test]
fn missing_scene_file() {
    let case = Case::new("noobj", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    std::fs::remove_file(case.dir.join("room.obj")).unwrap();
    case.expect_error(&["room.obj", "cannot read"]);
}

#[test]
fn missing_material_library() {
    let case = Case::new("nomtl", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    std::fs::remove_file(case.dir.join("room.mtl")).unwrap();
    case.expect_error(&["room.obj:1:", "room.mtl"]);
}

#[test]
fn unknown_key() {
    let case = Case::new("unknown", &job_with("seed = 1", "seed = 1\nsamples = 5"), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml:5:", "samples"]);
}

#[test]
fn missing_key() {
    let case = Case::new("missing", &job_with("paths = 10\n", ""), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "paths"]);
}

#[test]
fn malformed_obj_line() {
    let case = Case::new("objline", GOOD_JOB, &GOOD_OBJ.replace("v 1 0 1", "v 1 0"), GOOD_MTL);
    case.expect_error(&["room.obj:5:", "3 coordinates"]);
}

#[test]
fn unknown_obj_statement() {
    let case = Case::new("objkeyword", GOOD_JOB, &GOOD_OBJ.replace("v 1 0 1", "vv 1 0 1"), GOOD_MTL);
    case.expect_error(&["room.obj:5:", "unknown OBJ statement `vv`"]);
}

/// Not bad input: display statements are skipped silently, free-form geometry (which relight
/// does not trace) with one warning naming the first line, the count and the keywords.
#[test]
fn free_form_geometry_is_skipped_with_a_warning() {
    let obj = format!("{GOOD_OBJ}mg 1\nlod 2\nvp 0.5\ncstype bspline\ndeg 2\ncurv 0 1 1 2 3\nparm u 0 0 1 1\nend\ncurv 0 1 3 2 1\nend\n");
    let case = Case::new("freeform", GOOD_JOB, &obj, GOOD_MTL);
    case.expect_warning(
        &["room.obj:11: free-form geometry skipped (7 statements: cstype, deg, curv, parm, end)", "polygons"],
        1,
    );
    assert_eq!(case.render().1["warnings"].as_array().unwrap().len(), 1, "one warning for them all");
}

/// A disc of 256 vertices (a CAD cylinder's cap) is one patch; one of 257 is refused.
#[test]
fn faces_of_up_to_256_vertices() {
    let disc = |count: usize| {
        let mut obj = String::from("mtllib room.mtl\nusemtl white\n");
        for k in 0..count {
            let angle = k as f64 / count as f64 * std::f64::consts::TAU;
            obj += &format!("v {} 0 {}\n", 0.5 + 0.5 * angle.sin(), 0.5 + 0.5 * angle.cos());
        }
        obj + &format!("f {}\n", (1..=count).map(|i| i.to_string()).collect::<Vec<_>>().join(" "))
    };
    assert_eq!(Case::new("disc256", GOOD_JOB, &disc(256), GOOD_MTL).render().1["patches"], 1);
    Case::new("disc257", GOOD_JOB, &disc(257), GOOD_MTL).expect_error(&["room.obj:260:", "more than 256 vertices"]);
}

#[test]
fn face_index_out_of_range() {
    let case = Case::new("objindex", GOOD_JOB, &GOOD_OBJ.replace("f 1 4 3 2", "f 1 4 9 2"), GOOD_MTL);
    case.expect_error(&["room.obj:7:", "does not exist"]);
}

#[test]
fn malformed_mtl_line() {
    let case = Case::new("mtlline", GOOD_JOB, GOOD_OBJ, "newmtl white\nKd 0.5 half 0.5\n");
    case.expect_error(&["room.mtl:2:", "half"]);
}

#[test]
fn reflectance_of_one_or_more() {
    let case = Case::new("rho1", GOOD_JOB, GOOD_OBJ, "newmtl white\nKd 0.5 1.0 0.5\n");
    case.expect_error(&["room.mtl:2:", "[0, 1)"]);
}

#[test]
fn negative_reflectance() {
    let case = Case::new("rhoneg", GOOD_JOB, GOOD_OBJ, "newmtl white\nKd 0.5 -0.1 0.5\n");
    case.expect_error(&["room.mtl:2:", "[0, 1)"]);
}

#[test]
fn negative_power() {
    let case =
        Case::new("power", &job_with("power = [10.0, 10.0, 10.0]", "power = [10.0, -1.0, 10.0]"), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "light.power", "negative"]);
}

#[test]
fn zero_area_face() {
    let case = Case::new("zeroarea", GOOD_JOB, &format!("{GOOD_OBJ}v 2 0 0\nf 1 2 5\n"), GOOD_MTL);
    case.expect_error(&["room.obj:9:", "zero-area"]);
}

/// Not bad input: a non-planar quad (the original Cornell box data has them) renders, as its two
/// fan triangles, with a warning naming its line.
#[test]
fn non_planar_face_is_traced_as_triangles() {
    let case = Case::new("nonplanar", GOOD_JOB, &GOOD_OBJ.replace("v 1 0 1", "v 1 0.3 1"), GOOD_MTL);
    case.expect_warning(&["room.obj:7: non-planar face", "2 fan triangles"], 2);
}

/// A non-planar face that is not convex either is ear-clipped along its mean normal.
#[test]
fn non_planar_non_convex_face_is_traced_as_triangles() {
    let obj = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 2 0 0\nv 1 0.2 0.3\nv 1 0 2\nf 1 4 3 2\n";
    let case = Case::new("nonplanarconvex", GOOD_JOB, obj, GOOD_MTL);
    case.expect_warning(&["room.obj:7: non-planar", "non-convex face", "2 triangles", "a patch each"], 2);
}

/// Not bad input either: a non-convex face (a dart) is one patch, traced as the triangles of its
/// ear clipping, with a warning naming its line.
#[test]
fn non_convex_face_is_one_patch_of_triangles() {
    let obj = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 2 0 0\nv 1 0 0.3\nv 1 0 2\nf 1 4 3 2\n";
    let case = Case::new("nonconvex", GOOD_JOB, obj, GOOD_MTL);
    case.expect_warning(&["room.obj:7: non-convex face: one patch", "2 triangles"], 1);
}

/// A scene with many changed faces shows the first 8 notes on stderr and says how many more
/// there are; run.json lists them all.
#[test]
fn many_changed_faces_are_summarised_on_stderr() {
    let mut obj = String::from("mtllib room.mtl\nusemtl white\n");
    for dart in 0..12 {
        let x = dart as f32 * 3.0;
        obj += &format!("v {x} 0 0\nv {} 0 0\nv {} 0 0.3\nv {} 0 2\n", x + 2.0, x + 1.0, x + 1.0);
        obj += &format!("f {} {} {} {}\n", 4 * dart + 1, 4 * dart + 4, 4 * dart + 3, 4 * dart + 2);
    }
    let (stderr, summary) = Case::new("manynotes", GOOD_JOB, &obj, GOOD_MTL).render();
    assert_eq!(stderr.matches("non-convex face").count(), 8, "{stderr}");
    assert!(stderr.contains("and 4 more faces like those above"), "{stderr}");
    assert_eq!(summary["warnings"].as_array().unwrap().len(), 12);
    assert_eq!(summary["patches"], 12);
}

/// Not bad input: files as Windows editors and old exporters write them render like plain ones:
/// a byte-order mark on the job, OBJ and MTL, CRLF line ends, and Latin-1 bytes in an OBJ
/// comment and in a material name the OBJ and MTL spell alike.
#[test]
fn byte_order_marks_crlf_and_latin1_are_read() {
    let case = Case::new("encodings", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    let plain = case.render().1;
    let bom = |text: &str| [b"\xef\xbb\xbf".as_slice(), text.as_bytes()].concat();
    let latin1 = |text: &str| text.replace("white", "caf\u{e9}").chars().map(|c| c as u8).collect::<Vec<u8>>();
    let obj = format!("# cr\u{e9}\u{e9} par un exporteur\n{GOOD_OBJ}").replace('\n', "\r\n");
    std::fs::write(case.dir.join("job.toml"), bom(GOOD_JOB)).unwrap();
    std::fs::write(case.dir.join("room.obj"), [bom("").as_slice(), &latin1(&obj)].concat()).unwrap();
    std::fs::write(case.dir.join("room.mtl"), [bom("").as_slice(), &latin1(GOOD_MTL)].concat()).unwrap();
    let (stderr, summary) = case.render();
    assert!(stderr.is_empty(), "{stderr}");
    assert_eq!(summary["patches"], plain["patches"]);
    assert_eq!(summary["rays_nearest"], plain["rays_nearest"], "the same scene, the same walks");
}

/// Not bad input: a square with a vertex on its edge next to `v0` (as T-junction fixes leave
/// them) splits by `patch_size`: its fan's empty triangle is skipped, the other two give 25
/// cells each (it was refused, "cells too small").
#[test]
fn a_vertex_on_a_straight_edge_splits_with_patch_size() {
    let obj = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 0 0 0.5\nv 0 0 1\nv 1 0 1\nv 1 0 0\nf 1 2 3 4 5\n";
    let job = job_with("seed = 1\n", "seed = 1\npatch_size = 0.3\n");
    assert_eq!(Case::new("straightvertex", &job, obj, GOOD_MTL).render().1["patches"], 50);
}

/// A material without `Kd` is black, and the run says so, naming the first face that uses it.
#[test]
fn material_without_kd_is_black_with_a_warning() {
    let obj = format!("{GOOD_OBJ}f 1 3 2\n");
    let case = Case::new("nokd", GOOD_JOB, &obj, "newmtl white\nKa 0.1 0.1 0.1\n");
    case.expect_warning(&["room.obj:7: material `white` has no `Kd`", "black"], 2);
}

/// Not bad input: what an MTL asks for that relight does not do (an emission above zero, a
/// diffuse texture) is noted at the first face using it; `Ke 0 0 0`, many exporters' default,
/// is not.
#[test]
fn emission_and_textures_are_noted() {
    let quiet = Case::new("ke0", GOOD_JOB, GOOD_OBJ, &format!("{GOOD_MTL}Ke 0.000 0.000 0.000\n"));
    assert_eq!(quiet.render().1["warnings"].as_array().unwrap().len(), 0);
    let mtl = format!("{GOOD_MTL}Ke 5 5 5\nmap_Kd wood.png\n");
    let (stderr, summary) = Case::new("ke", GOOD_JOB, &format!("{GOOD_OBJ}f 1 3 2\n"), &mtl).render();
    let warnings = summary["warnings"].as_array().unwrap();
    assert_eq!(warnings.len(), 2, "one note each, at the first face: {stderr}");
    assert!(warnings[0].as_str().unwrap().contains("room.obj:7: material `white`: its `Ke` emission is ignored"));
    assert!(warnings[1].as_str().unwrap().contains("its `map_Kd` texture is ignored"));
}

/// Not bad input: `mtllib` may name several files, as the format allows.
#[test]
fn mtllib_with_several_files() {
    let obj = GOOD_OBJ.replace("mtllib room.mtl", "mtllib room.mtl more.mtl") + "usemtl grey\nf 1 3 2\n";
    let case = Case::new("mtllibs", GOOD_JOB, &obj, GOOD_MTL);
    std::fs::write(case.dir.join("more.mtl"), "newmtl grey\nKd 0.3 0.3 0.3\n").unwrap();
    assert_eq!(case.render().1["patches"], 2);
    // A missing one of them is reported as the statement's error.
    std::fs::remove_file(case.dir.join("more.mtl")).unwrap();
    case.expect_error(&["room.obj:1:", "room.mtl more.mtl"]);
}

#[test]
fn self_intersecting_face() {
    let obj = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 2 0 1\nv 2 0 0\nv 0 0 2\nf 1 2 3 4\n";
    let case = Case::new("bowtie", GOOD_JOB, obj, GOOD_MTL);
    case.expect_error(&["room.obj:7:", "self-intersecting"]);
}

#[test]
fn nan_in_obj() {
    let case = Case::new("nanobj", GOOD_JOB, &GOOD_OBJ.replace("v 1 0 1", "v 1 nan 1"), GOOD_MTL);
    case.expect_error(&["room.obj:5:", "not finite"]);
}

#[test]
fn nan_in_job() {
    let case = Case::new("nanjob", &job_with("[0.5, 0.9, 0.5]", "[0.5, nan, 0.5]"), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "light.positions[0]", "not finite"]);
}

#[test]
fn zero_frames() {
    let case = Case::new("frames", &job_with("positions = [[0.5, 0.9, 0.5]]", "positions = []"), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "light.positions", "zero frames"]);
}

#[test]
fn zero_frames_in_a_path() {
    let job = job_with(
        "positions = [[0.5, 0.9, 0.5]]",
        "path = { from = [0.5, 0.9, 0.5], to = [0.6, 0.9, 0.5], frames = 0 }",
    );
    let case = Case::new("pathframes", &job, GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "light.path.frames"]);
}

#[test]
fn zero_area_light() {
    let case = Case::new("light", &job_with("v = [0.0, 0.0, 0.2]", "v = [0.4, 0.0, 0.0]"), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "light.u", "no area"]);
}

#[test]
fn zero_paths() {
    let case = Case::new("paths", &job_with("paths = 10", "paths = 0"), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["job.toml", "paths"]);
}

#[test]
fn bad_flag_value() {
    let case = Case::new("flag", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    case.expect_error_with(&["--paths", "0"], &["--paths"]);
}

#[test]
fn unknown_material() {
    let case = Case::new("usemtl", GOOD_JOB, &GOOD_OBJ.replace("usemtl white", "usemtl black"), GOOD_MTL);
    case.expect_error(&["room.obj:2:", "black"]);
}

/// An L-shaped face: one non-convex patch.
const L_OBJ: &str =
    "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 0 0 2\nv 1 0 2\nv 1 0 1\nv 2 0 1\nv 2 0 0\nf 1 2 3 4 5 6\n";

/// Parsers never panic: thousands of seeded mutations of valid job, OBJ (a quad, or an L) and
/// MTL texts each either load or fail with an error (the panic-free guarantee; the error text is
/// tested above).
#[test]
fn mutated_inputs_never_panic() {
    let corpus: Vec<u8> = b"0123456789 -.e/#[]{}=\"\nvfKd".to_vec();
    let mut state = 0x1234_5678_9abc_def0u64;
    let mut next = || {
        state = relight_engine::rng::splitmix64(state);
        state
    };
    let mut failures = 0;
    for round in 0..3000 {
        // Every other OBJ round mutates an L-shaped face, which takes the ear-clipping paths.
        let obj = if round % 2 == 0 { GOOD_OBJ } else { L_OBJ };
        let mut texts = [GOOD_JOB.as_bytes().to_vec(), obj.as_bytes().to_vec(), GOOD_MTL.as_bytes().to_vec()];
        let target = (round % 3) as usize;
        for _ in 0..1 + next() % 4 {
            let text = &mut texts[target];
            let at = (next() % (text.len() as u64 + 1)) as usize;
            match next() % 3 {
                0 if at < text.len() => {
                    text.remove(at);
                }
                1 => text.insert(at, corpus[(next() % corpus.len() as u64) as usize]),
                _ if at < text.len() => text[at] = corpus[(next() % corpus.len() as u64) as usize],
                _ => {}
            }
        }
        let [job, obj, mtl] = texts.map(|t| String::from_utf8_lossy(&t).into_owned());
        let b = bundle("fuzz", &job, &obj, &mtl);
        let outcome = std::panic::catch_unwind(|| match b.job() {
            Ok(job) => b.scene(&job).map(|_| ()).map_err(|e| e.to_string()),
            Err(e) => Err(e.to_string()),
        });
        match outcome {
            Ok(Err(message)) => {
                assert!(!message.contains('\n'), "multi-line error: {message}");
                failures += 1;
            }
            Ok(Ok(())) => {}
            Err(_) => panic!("parser panicked on mutation {round}:\n{job}\n{obj}\n{mtl}"),
        }
    }
    assert!(failures > 500, "the mutations should break most inputs ({failures} errors)");
}

#[test]
fn unknown_sides() {
    let job = job_with("seed = 1\n", "seed = 1\nsides = \"both\"\n");
    Case::new("sides", &job, GOOD_OBJ, GOOD_MTL).expect_error(&["job.toml:5:", "both", "one", "split"]);
}

/// A study of a job with split sides is refused with one line naming the job and the fix: its
/// references are one value per patch.
#[test]
fn a_study_of_split_sides_is_refused() {
    let job = job_with("seed = 1\n", "seed = 1\nsides = \"split\"\n");
    let case = Case::new("study-sides", &job, GOOD_OBJ, GOOD_MTL);
    let study = "job = \"job.toml\"\nreference = \"solve\"\npaths = [10]\nframes = [1]\n";
    std::fs::write(case.dir.join("study.toml"), study).unwrap();
    let output = Command::new(binary("relight"))
        .args(["study", case.dir.join("study.toml").to_str().unwrap(), "--quiet", "--out"])
        .arg(case.dir.join("out"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "not one line: {stderr}");
    assert!(stderr.contains("job.toml") && stderr.contains("sides = \"one\""), "{stderr}");
}

/// A vector of the job is exactly three numbers: a fourth was dropped without a word (and two
/// refused), in every vector key.
#[test]
fn vectors_of_other_than_three_numbers_are_refused() {
    for (from, to, key, count) in [
        ("u = [0.2, 0.0, 0.0]", "u = [0.2, 0.0, 0.0, 9.0]", "light.u", "got 4 numbers"),
        ("v = [0.0, 0.0, 0.2]", "v = [0.0, 0.2]", "light.v", "got 2 numbers"),
        ("power = [10.0, 10.0, 10.0]", "power = [10.0, 10.0, 10.0, 10.0]", "light.power", "got 4 numbers"),
        ("[[0.5, 0.9, 0.5]]", "[[0.5, 0.9, 0.5, 1.0]]", "light.positions[0]", "got 4 numbers"),
        (
            "[[0.5, 0.9, 0.5]]",
            "[[0.5, 0.9, 0.5]]\n[camera]\neye = [0.5, 0.5, -1, 2]\nlook_at = [0.5, 0.5, 0]",
            "camera.eye",
            "got 4 numbers",
        ),
    ] {
        let case =
            Case::new(&format!("vector-{}", key.replace(['[', ']', '.'], "")), &job_with(from, to), GOOD_OBJ, GOOD_MTL);
        case.expect_error(&["job.toml", key, count, "exactly three"]);
    }
}

/// Inputs are read only from regular files: a scene that is a device never ends (it was read
/// until memory ran out), a FIFO with no writer blocked forever, and a folder is no file.
#[test]
fn inputs_that_are_not_regular_files_are_refused() {
    let case = Case::new("devices", &job_with("scene = \"room.obj\"", "scene = \"/dev/zero\""), GOOD_OBJ, GOOD_MTL);
    case.expect_error(&["/dev/zero", "not a regular file"]);
    let obj = GOOD_OBJ.replace("mtllib room.mtl", "mtllib /dev/urandom");
    Case::new("urandom", GOOD_JOB, &obj, GOOD_MTL).expect_error(&["room.obj:1:", "/dev/urandom", "not a regular file"]);
    let fifo = Case::new("fifo", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    std::fs::remove_file(fifo.dir.join("room.obj")).unwrap();
    let status = Command::new("mkfifo").arg(fifo.dir.join("room.obj")).status().expect("mkfifo (coreutils)");
    assert!(status.success());
    fifo.expect_error(&["room.obj", "not a regular file"]);
    let folder = Case::new("folder", &job_with("scene = \"room.obj\"", "scene = \".\""), GOOD_OBJ, GOOD_MTL);
    folder.expect_error(&["is a folder, not a regular file"]);
}

/// Each kind of input has a size cap, checked before the file is read whole: a job file of
/// 17 MiB (a valid one: the rest is a comment) is refused.
#[test]
fn a_job_file_over_its_cap_is_refused() {
    let job = format!("{GOOD_JOB}# {}\n", "x".repeat(17 << 20));
    Case::new("bigjob", &job, GOOD_OBJ, GOOD_MTL)
        .expect_error(&["job.toml", "17 MiB is more than a job file may be (16 MiB)"]);
}

/// An MTL that is not an MTL is refused, naming its line: the OBJ itself, the job file, bytes
/// of a picture (each was read as a library without complaint, and gave no materials or black
/// ones); a genuine MTL with the statements exporters write still loads.
#[test]
fn an_mtl_that_is_not_a_material_library_is_refused() {
    let obj_as_mtl = GOOD_OBJ.replace("mtllib room.mtl", "mtllib room.obj");
    Case::new("objmtl", GOOD_JOB, &obj_as_mtl, GOOD_MTL).expect_error(&["room.obj:1:", "`mtllib` is an OBJ statement"]);
    let job_as_mtl = GOOD_OBJ.replace("mtllib room.mtl", "mtllib job.toml");
    Case::new("jobmtl", GOOD_JOB, &job_as_mtl, GOOD_MTL)
        .expect_error(&["job.toml:1:", "unknown MTL statement `scene`"]);
    let picture = Case::new("pngmtl", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    std::fs::write(picture.dir.join("room.mtl"), b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR\0\0\x01\0").unwrap();
    picture.expect_error(&["room.mtl:1:", "unknown MTL statement"]);
    Case::new("nonewmtl", GOOD_JOB, GOOD_OBJ, "Kd 0.5 0.5 0.5\n").expect_error(&["room.mtl:1:", "before any `newmtl`"]);
    Case::new("onlyskipped", GOOD_JOB, GOOD_OBJ, "Ns 10\nillum 2\n").expect_error(&["room.mtl:1:", "without `newmtl`"]);
    let exported = "# Blender MTL File\nnewmtl white\nNs 250\nKa 1 1 1\nKd 0.5 0.5 0.5\nKs 0.5 0.5 0.5\nKe 0 0 0\nNi 1.45\nd 1\nillum 2\nmap_Bump -bm 1 n.png\nPr 0.5\nTf 1 1 1\n";
    assert_eq!(Case::new("blendermtl", GOOD_JOB, GOOD_OBJ, exported).render().1["patches"], 1);
}

/// A `reuse_window` or `sampling` that is not one of theirs is refused in one line naming the
/// key and what it takes (a float once gave serde's "did not match any variant of untagged enum").
#[test]
fn a_bad_reuse_window_or_sampling_is_refused() {
    for (name, value, expected) in [
        ("w-name", "\"sometimes\"", "\"sometimes\": use \"auto\", \"full\" or 0 to"),
        ("w-negative", "-3", "-3: use \"auto\""),
        ("w-float", "1.5", "1.5: use \"auto\""),
    ] {
        let job = job_with("seed = 1\n", &format!("seed = 1\nreuse_window = {value}\n"));
        Case::new(name, &job, GOOD_OBJ, GOOD_MTL).expect_error(&["job.toml: key `reuse_window`", expected]);
    }
    let job = job_with("seed = 1\n", "seed = 1\nsampling = \"sobol\"\n");
    Case::new("sampling", &job, GOOD_OBJ, GOOD_MTL).expect_error(&["job.toml:", "`sobol`", "`qmc` or `mc`"]);
}

/// A `continuations` that is not `auto` or 1 to 16 is refused in one line naming the key and what
/// it takes, in the job file and as a flag.
#[test]
fn a_bad_continuations_is_refused() {
    for (name, value, expected) in [
        ("c-zero", "0", "0: use \"auto\" or a whole number of walks from 1 to 16"),
        ("c-many", "17", "17: use \"auto\""),
        ("c-float", "2.5", "2.5: use \"auto\""),
        ("c-name", "\"often\"", "`often`: use \"auto\""),
    ] {
        let job = job_with("seed = 1\n", &format!("seed = 1\ncontinuations = {value}\n"));
        Case::new(name, &job, GOOD_OBJ, GOOD_MTL).expect_error(&["job.toml: key `continuations`", expected]);
    }
    for good in ["\"auto\"", "1", "16"] {
        let job = job_with("seed = 1\n", &format!("seed = 1\ncontinuations = {good}\n"));
        Case::new("c-good", &job, GOOD_OBJ, GOOD_MTL).render();
    }
}

/// A patch_size that rounds to zero in f32 (where faces are split) is refused like zero.
#[test]
fn a_patch_size_that_rounds_to_zero_is_refused() {
    let job = job_with("seed = 1\n", "seed = 1\npatch_size = 1e-50\n");
    Case::new("patch0", &job, GOOD_OBJ, GOOD_MTL).expect_error(&["job.toml", "patch_size", "positive length"]);
}

/// A `patch_size` far below the scene's size is refused before a face is split, naming the
/// key, the patch count and a size that fits: 1e-9 panicked (capacity overflow), 1e-6 aborted
/// allocating 240 GB, 1e-4 grew until killed (here: until the test's 4 GiB limit).
#[test]
fn a_patch_size_far_below_the_scene_is_refused_before_splitting() {
    for (size, count) in [("1e-9", "1.00e18 patches"), ("1e-6", "1.00e12 patches"), ("1e-4", "100000000 patches")] {
        let job = job_with("seed = 1\n", &format!("seed = 1\npatch_size = {size}\n"));
        let case = Case::new(&format!("tiny{size}"), &job, GOOD_OBJ, GOOD_MTL);
        case.expect_error(&["job.toml: key `patch_size`", count, "more than the 20000000 relight takes", "or more"]);
    }
}

/// Every size a job implies is checked against the machine's memory before it is allocated:
/// a sum of 100,000 frames x 1,000,000 patches (2.2 TiB), the pictures of 100 frames of
/// 16,384 x 16,384 pixels (the view alone 60 GiB), and, with RELIGHT_MEMORY_LIMIT, a job just
/// larger than the limit; each is one line naming the key, the size and the fix.
#[test]
fn a_job_larger_than_memory_is_refused_before_allocating() {
    let long = job_with(
        "positions = [[0.5, 0.9, 0.5]]",
        "path = { from = [0.4, 0.9, 0.5], to = [0.6, 0.9, 0.5], frames = 100000 }",
    )
    .replace("seed = 1\n", "seed = 1\npatch_size = 0.001\n")
    .replace("paths = 10", "paths = 1");
    Case::new("hugesum", &long, GOOD_OBJ, GOOD_MTL).expect_error(&[
        "job.toml: key `reuse_window`: the sums of 100000 frames x 1000000 patches (x 3 channels x 8 bytes) a thread holds",
        "2.2 TiB",
        "more than the",
        "full reuse holds every frame's sum at once: use reuse_window = 4",
    ]);
    let positions = format!("positions = [{}]", vec!["[0.5, 0.9, 0.5]"; 100].join(", "));
    let camera = "[camera]\neye = [0.5, 0.5, -1]\nlook_at = [0.5, 0.5, 0]\nwidth = 16384\nheight = 16384";
    let job = job_with("positions = [[0.5, 0.9, 0.5]]", &format!("{positions}\n{camera}"));
    Case::new("hugepictures", &job, GOOD_OBJ, GOOD_MTL)
        .expect_error(&["key `camera`: 100 pictures of 16384 x 16384 pixels", "use a smaller camera.width"]);
    let limited = Case::new("limit", &job_with("seed = 1\n", "seed = 1\npatch_size = 0.01\n"), GOOD_OBJ, GOOD_MTL);
    let mut command = Command::new(binary("relight"));
    command
        .args(["render", limited.dir.join("job.toml").to_str().unwrap(), "--quiet", "--threads", "1", "--out"])
        .arg(limited.dir.join("out"));
    expect_refusal(
        command.env("RELIGHT_MEMORY_LIMIT", "4M"),
        &["key `patch_size`: the scene's 10000 patches and their BVH", "more than the 4 MiB RELIGHT_MEMORY_LIMIT"],
    );
    assert!(limited.render().1["patches"] == 10000, "the same job renders without the limit");
}

/// `--threads` and `--local-workers` are bounded (4 per core, at most 1024 and 64): 100,000
/// threads started hundreds and hung; 100,000 local workers started 1,500 processes.
#[test]
fn threads_and_local_workers_are_bounded() {
    let case = Case::new("threads", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    case.expect_error_with(&["--threads", "100000"], &["--threads 100000: use 1 to", "per core"]);
    case.expect_error_with(&["--local-workers", "100000"], &["--local-workers 100000: use 0 to", "relight serve"]);
    case.expect_error_with(&["--threads", "0"], &["--threads 0: use 1 to"]);
}

/// The verification flags `render --local-workers` shares with `serve` are checked before any work.
#[test]
fn verification_flags_of_render_are_checked() {
    let case = Case::new("verification-flags", GOOD_JOB, GOOD_OBJ, GOOD_MTL);
    case.expect_error_with(&["--local-workers", "1", "--audit-rate", "1.5"], &["--audit-rate 1.5", "from 0 to 1"]);
    case.expect_error_with(&["--local-workers", "1", "--audit-budget=-1"], &["--audit-budget -1", "from 0 to 1"]);
}
