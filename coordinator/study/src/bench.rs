//! `relight bench JOB --out DIR`: ray throughput on the real query path (`Accel::nearest`,
//! `Accel::occluded`) with fixed, seeded, incoherent rays of the kind the walks trace — origins
//! uniform on the patches (area-weighted), cosine directions about the patch normal; shadow
//! segments from such origins to uniform points of the light. Measured on 1 and 2 threads.
//!
//! The reuse loop's shadow rays are measured as they are traced there: from first hits `y` of
//! light paths of the middle position to the same light point at every other position that
//! faces `y`, all of one vertex at a time through `Accel::occluded_many` (packets), on one
//! thread; their cost is reported as a fraction of a nearest-hit ray.
//! The pipeline's own rays are measured too: the nearest-hit rays the walks of paths spread over
//! every frame trace (first rays from the light, then every bounce), recorded by
//! `Renderer::walk_rays`, on one thread: the rays the classical pipeline's rate counts.
//! The scene's triangles and the rays are written to DIR (`triangles.f32`, `rays.f32`,
//! `segments.f32`, `walk_rays.f32`, little-endian) so that `docs/bench/embree.py` traces exactly
//! the same rays.

use rayon::prelude::*;
use relight_engine::bvh::{PacketScratch, Plane, ShadowTarget, Visits};
use relight_engine::rng::{Stream, StreamKind};
use relight_engine::sampling::cosine_hemisphere;
use relight_engine::sides::Arrival;
use relight_engine::Renderer;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

#[derive(Serialize)]
pub struct RayBench {
    pub triangles: usize,
    /// Primitives relight traces the same surfaces as (a parallelogram patch is one, not two).
    pub primitives: usize,
    pub rays: usize,
    pub nearest_rays_per_second: [f64; 2],
    pub occlusion_rays_per_second: [f64; 2],
    pub nearest_hits: usize,
    /// The walks' own nearest-hit rays (`Renderer::walk_rays`): how many, their rate on one
    /// thread, and the nodes and leaves one visits.
    pub walk_rays: usize,
    pub walk_nearest_rays_per_second: f64,
    pub nodes_per_walk_ray: f64,
    pub leaves_per_walk_ray: f64,
    /// BVH nodes and leaves a nearest-hit ray visits on average: the tree's quality, free of
    /// timing noise.
    pub nodes_per_nearest_ray: f64,
    pub leaves_per_nearest_ray: f64,
    /// Wide nodes of the BVH.
    pub nodes: usize,
    /// Shadow rays per second through `Accel::occluded_many` on one thread (reuse-loop rays).
    pub packet_shadow_rays_per_second: f64,
    /// The time of one such shadow ray over that of one nearest-hit ray (one thread).
    pub shadow_ray_cost: f64,
    /// Shadow rays whose packet answer differs from `Accel::occluded` on the same segment
    /// (must be 0).
    pub packet_disagreements: usize,
    pub occluded: usize,
    /// Segments where the any-hit answer differs from a nearest-hit query along the segment
    /// (must be 0 but for hits within float noise of the segment's end).
    pub occlusion_disagreements: usize,
}

struct Rays {
    origins: Vec<glam::Vec3>,
    directions: Vec<glam::Vec3>,
    planes: Vec<usize>,
    targets: Vec<glam::Vec3>,
}

fn make_rays(renderer: &Renderer, count: usize) -> Rays {
    let patches = &renderer.scene.patches;
    let total: f64 = patches.iter().map(|p| p.area).sum();
    let mut cumulative = Vec::with_capacity(patches.len());
    let mut sum = 0.0;
    for p in patches {
        sum += p.area / total;
        cumulative.push(sum);
    }
    let mut rng = Stream::new(0xBE7C4, StreamKind::Walk, 0, 0);
    let pose = &renderer.light.poses[renderer.frames() / 2];
    let mut rays = Rays { origins: vec![], directions: vec![], planes: vec![], targets: vec![] };
    for _ in 0..count {
        let u = rng.next_f32() as f64;
        let i = cumulative.partition_point(|c| *c < u).min(patches.len() - 1);
        let patch = &patches[i];
        let origin = patch.uniform_point(rng.next_f32(), rng.next_f32(), rng.next_f32());
        let normal = patch.normal; // scenes face their rooms: walks leave patches on this side
        rays.origins.push(origin);
        rays.directions.push(cosine_hemisphere(normal, &mut rng));
        rays.planes.push(i);
        rays.targets.push(pose.point(rng.next_f32() - 0.5, rng.next_f32() - 0.5));
    }
    rays
}

/// About `count` nearest-hit rays of the walks of paths spread evenly over the job's ids (so
/// over every frame), in the order the walks trace them.
fn walk_rays(renderer: &Renderer, count: usize) -> Vec<(glam::Vec3, glam::Vec3, Plane)> {
    let total = renderer.total_paths();
    // A path traces about 1 / (1 - rho) rays; a third of the count in paths is plenty.
    let paths = (count as u64 / 3).clamp(1, total.max(1));
    let mut rays = renderer.walk_rays((0..paths).map(|k| k * total / paths));
    rays.truncate(count);
    rays
}

fn write_f32(path: &Path, values: impl Iterator<Item = f32>) -> Result<(), String> {
    let bytes: Vec<u8> = values.flat_map(f32::to_le_bytes).collect();
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Rays per second of `query` over all rays on a pool of `threads`, best of three passes.
fn rate(threads: usize, count: usize, query: &(dyn Fn(usize) -> bool + Sync)) -> (f64, usize) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a pool");
    let mut best = 0.0f64;
    let mut positives = 0;
    for _ in 0..3 {
        let start = Instant::now();
        positives = pool.install(|| (0..count).into_par_iter().with_min_len(1024).filter(|&i| query(i)).count());
        best = best.max(count as f64 / start.elapsed().as_secs_f64());
    }
    (best, positives)
}

/// The reuse loop's shadow rays: per first hit `y` of a light path from the middle position,
/// the segments to the same light point at the other positions facing `y` and on the side of
/// `y`'s plane the path arrived on (the side rule: the reuse loop casts no others).
struct ShadowSets {
    vertices: Vec<(glam::Vec3, usize)>,
    targets: Vec<Vec<ShadowTarget>>,
    /// The light's plane per position, which the targets index.
    light_planes: Vec<Plane>,
}

fn make_shadow_sets(renderer: &Renderer, count: usize) -> ShadowSets {
    let mut rng = Stream::new(0x5AD0, StreamKind::Walk, 0, 0);
    let poses = &renderer.light.poses;
    let j = poses.len() / 2;
    let light_planes: Vec<Plane> = poses.iter().map(|p| renderer.accel.plane(p.normal, p.centre)).collect();
    let mut sets = ShadowSets { vertices: vec![], targets: vec![], light_planes };
    while sets.vertices.len() < count {
        let (s, t) = (rng.next_f32() - 0.5, rng.next_f32() - 0.5);
        let x = poses[j].point(s, t);
        let direction = cosine_hemisphere(poses[j].normal, &mut rng);
        let Some(hit) = renderer.accel.nearest(x, direction, &sets.light_planes[j]) else { continue };
        let y = x + direction * hit.distance;
        let normal = renderer.scene.patches[hit.patch as usize].normal;
        let arrival = Arrival::of(direction, normal);
        let serves = |m: usize| {
            let d = y - poses[m].point(s, t);
            d.dot(poses[m].normal) > 0.0 && Arrival::of(d, normal) == arrival
        };
        let targets = (0..poses.len())
            .filter(|&m| m != j && serves(m))
            .map(|m| ShadowTarget { point: poses[m].point(s, t), plane: m as u32 })
            .collect();
        sets.vertices.push((y, hit.patch as usize));
        sets.targets.push(targets);
    }
    sets
}

pub fn run(renderer: &Renderer, count: usize, out: &Path) -> Result<RayBench, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let rays = make_rays(renderer, count);
    let triangles: Vec<[glam::Vec3; 3]> =
        renderer.scene.patches.iter().flat_map(|p| p.triangles().collect::<Vec<_>>()).collect();
    write_f32(&out.join("triangles.f32"), triangles.iter().flat_map(|t| t.iter().flat_map(|v| v.to_array())))?;
    write_f32(
        &out.join("rays.f32"),
        rays.origins.iter().zip(&rays.directions).flat_map(|(o, d)| o.to_array().into_iter().chain(d.to_array())),
    )?;
    write_f32(
        &out.join("segments.f32"),
        rays.origins.iter().zip(&rays.targets).flat_map(|(o, t)| o.to_array().into_iter().chain(t.to_array())),
    )?;
    let walk = walk_rays(renderer, count);
    write_f32(
        &out.join("walk_rays.f32"),
        walk.iter().flat_map(|(o, d, _)| o.to_array().into_iter().chain(d.to_array())),
    )?;
    let walk_nearest = |i: usize| renderer.accel.nearest(walk[i].0, walk[i].1, &walk[i].2).is_some();
    let (w1, _) = rate(1, walk.len(), &walk_nearest);
    let planes = renderer.accel.patch_planes(&renderer.scene);
    let pose = &renderer.light.poses[renderer.frames() / 2];
    let light_plane = renderer.accel.plane(pose.normal, pose.centre);
    let nearest =
        |i: usize| renderer.accel.nearest(rays.origins[i], rays.directions[i], &planes[rays.planes[i]]).is_some();
    let occluded =
        |i: usize| renderer.accel.occluded(rays.origins[i], &planes[rays.planes[i]], rays.targets[i], &light_plane);
    let (n1, hits) = rate(1, count, &nearest);
    let (n2, _) = rate(2, count, &nearest);
    let (o1, blocked) = rate(1, count, &occluded);
    let (o2, _) = rate(2, count, &occluded);
    let disagreements = (0..count)
        .into_par_iter()
        .filter(|&i| {
            let (o, t) = (rays.origins[i], rays.targets[i]);
            let d = (t - o).normalize();
            let by_nearest =
                renderer.accel.nearest(o, d, &planes[rays.planes[i]]).is_some_and(|h| h.distance < o.distance(t));
            by_nearest != occluded(i)
        })
        .count();
    let (packet_rate, packet_disagreements) = shadow_packets(renderer, &planes, count / 16);
    let (nodes_per_nearest_ray, leaves_per_nearest_ray) =
        visits_per_ray(renderer, (0..count).map(|i| (rays.origins[i], rays.directions[i], &planes[rays.planes[i]])));
    let (nodes_per_walk_ray, leaves_per_walk_ray) = visits_per_ray(renderer, walk.iter().map(|(o, d, p)| (*o, *d, p)));
    Ok(RayBench {
        packet_shadow_rays_per_second: packet_rate,
        shadow_ray_cost: n1 / packet_rate,
        packet_disagreements,
        occlusion_disagreements: disagreements,
        triangles: triangles.len(),
        primitives: renderer.accel.primitive_count(),
        rays: count,
        nearest_rays_per_second: [n1, n2],
        occlusion_rays_per_second: [o1, o2],
        nearest_hits: hits,
        walk_rays: walk.len(),
        walk_nearest_rays_per_second: w1,
        nodes_per_walk_ray,
        leaves_per_walk_ray,
        nodes_per_nearest_ray,
        nodes: renderer.accel.node_count(),
        leaves_per_nearest_ray,
        occluded: blocked,
    })
}

/// The nodes and leaves a nearest-hit query visits on average over `rays`.
fn visits_per_ray<'a>(
    renderer: &Renderer,
    rays: impl Iterator<Item = (glam::Vec3, glam::Vec3, &'a Plane)>,
) -> (f64, f64) {
    let (mut visits, mut count) = (Visits::default(), 0u64);
    for (origin, direction, plane) in rays {
        renderer.accel.nearest_counted(origin, direction, plane, &mut visits);
        count += 1;
    }
    let per_ray = |total: u64| total as f64 / count.max(1) as f64;
    (per_ray(visits.nodes), per_ray(visits.leaves))
}

/// Shadow rays per second through `occluded_many` on one thread, best of three passes, and the
/// number of answers differing from single-ray `occluded`.
fn shadow_packets(renderer: &Renderer, planes: &[Plane], vertices: usize) -> (f64, usize) {
    let sets = make_shadow_sets(renderer, vertices.max(1));
    let rays: usize = sets.targets.iter().map(Vec::len).sum();
    let (mut blocked, mut scratch) = (Vec::new(), PacketScratch::default());
    let mut best = 0.0f64;
    for _ in 0..3 {
        let start = Instant::now();
        for ((y, patch), targets) in sets.vertices.iter().zip(&sets.targets) {
            renderer.accel.occluded_many(*y, &planes[*patch], &sets.light_planes, targets, &mut blocked, &mut scratch);
            std::hint::black_box(&blocked);
        }
        best = best.max(rays as f64 / start.elapsed().as_secs_f64());
    }
    let mut disagreements = 0;
    for ((y, patch), targets) in sets.vertices.iter().zip(&sets.targets) {
        renderer.accel.occluded_many(*y, &planes[*patch], &sets.light_planes, targets, &mut blocked, &mut scratch);
        disagreements += targets
            .iter()
            .zip(&blocked)
            .filter(|(t, &b)| {
                renderer.accel.occluded(*y, &planes[*patch], t.point, &sets.light_planes[t.plane as usize]) != b
            })
            .count();
    }
    (best, disagreements)
}
