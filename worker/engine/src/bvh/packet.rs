//! Shadow rays as packets: the segments from one path vertex `y` to the light points `x_m` of
//! the other positions (the paper's `V(x_m, y)`, (5)) share their origin and nearly their
//! direction. Consecutive rays with the same direction signs and within a cone
//! ([`COHERENT`]) form a packet of up to [`PACKET`] rays, traced through one traversal: one
//! box test per node for the whole packet ([`super::node::PacketTest`]: interval arithmetic on
//! the rays' `1/d`, and the box holding every segment, which culls the boxes beside or beyond
//! the packet's ends that intervals keep; all eight children in one AVX register where the CPU
//! has it), triangle tests four or eight rays at a time ([`RayGroup`]: SSE or AVX lanes), and a
//! ray leaves the packet at its first blocker. A ray with no coherent neighbour is traced
//! alone. Before any ray test, a leaf's triangles in the vertex's own plane are dropped (they
//! never block), and so are those whose plane has the vertex and every light point of the
//! packet on one side ([`super::triangle::Tri4::apart`]): most triangles a packet meets.
//!
//! Each answer equals [`Accel::occluded`]'s for the same segment: the same rays, the same
//! triangle test lane by lane, and a conservative node test.

use super::node::{BoxPacket, PacketTest};
use super::triangle::{Ray, RayGroup, Rays4, Tri};
use super::{Accel, Plane};
use glam::{Vec3, Vec3A};

/// Rays per packet: one bit each in a `u32` mask.
pub const PACKET: usize = 32;

/// A packet holds rays whose directions are within about 26 degrees of its first ray's
/// (`cos >= 0.9`). Wider packets enter more nodes, but most of the triangles they meet are
/// skipped whole ([`super::triangle::Tri4::apart`]), so packets this wide beat both single rays
/// and narrower packets, on spread and on close positions (`docs/engine-notes.md#packets`).
const COHERENT: f32 = 0.9;

/// The far end of a shadow ray: a light point and the index, in the caller's table of planes,
/// of the plane whose triangles the ray ignores (16 bytes: a reuse path writes one per other
/// position).
#[derive(Clone, Copy, Debug)]
pub struct ShadowTarget {
    pub point: Vec3,
    pub plane: u32,
}

/// Reusable buffers of [`Accel::occluded_many`].
#[derive(Default)]
pub struct PacketScratch {
    /// `(target index, ray)` of the packet being gathered.
    rays: Vec<(u32, Ray)>,
}

/// Coherent segments from one vertex, traced together: the vertex, its plane, the
/// `(target index, ray)` of each segment, all of the vertex's targets and their planes' table.
struct Packet<'a> {
    from: Vec3A,
    from_plane: &'a Plane,
    planes: &'a [Plane],
    rays: &'a [(u32, Ray)],
    targets: &'a [ShadowTarget],
}

impl Accel {
    /// `blocked[i] = occluded(from, from_plane, targets[i].point, &planes[targets[i].plane])` for
    /// every target, traced as packets.
    pub fn occluded_many(
        &self,
        from: Vec3,
        from_plane: &Plane,
        planes: &[Plane],
        targets: &[ShadowTarget],
        blocked: &mut Vec<bool>,
        scratch: &mut PacketScratch,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: `avx` is set only where the CPU has AVX2 and FMA (`Accel::build`).
            return unsafe { self.occluded_many_avx(from, from_plane, planes, targets, blocked, scratch) };
        }
        self.occluded_many_with(from, from_plane, planes, targets, blocked, scratch)
    }

    /// [`Accel::occluded_many`] compiled for AVX2: the segments are gathered with three-operand
    /// instructions (the SSE build copied registers around every one). The same IEEE operations
    /// (no fused multiply-adds), so the same rays.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn occluded_many_avx(
        &self,
        from: Vec3,
        from_plane: &Plane,
        planes: &[Plane],
        targets: &[ShadowTarget],
        blocked: &mut Vec<bool>,
        scratch: &mut PacketScratch,
    ) {
        self.occluded_many_with(from, from_plane, planes, targets, blocked, scratch)
    }

    #[inline(always)]
    fn occluded_many_with(
        &self,
        from: Vec3,
        from_plane: &Plane,
        planes: &[Plane],
        targets: &[ShadowTarget],
        blocked: &mut Vec<bool>,
        scratch: &mut PacketScratch,
    ) {
        blocked.clear();
        blocked.resize(targets.len(), false);
        scratch.rays.clear();
        let vertex = Vec3A::from(from);
        for (index, target) in targets.iter().enumerate() {
            let Some(ray) = self.segment(from, target.point) else { continue };
            // A packet holds consecutive rays with the direction signs of its first one (the
            // signs of d are those of 1/d, -0 included) and within a cone of it.
            if let Some(&(_, first)) = scratch.rays.first() {
                if ray.direction.is_negative_bitmask() != first.direction.is_negative_bitmask()
                    || ray.direction.dot(first.direction) < COHERENT
                    || scratch.rays.len() == PACKET
                {
                    self.flush(&Packet { from: vertex, from_plane, planes, rays: &scratch.rays, targets }, blocked);
                    scratch.rays.clear();
                }
            }
            scratch.rays.push((index as u32, ray));
        }
        self.flush(&Packet { from: vertex, from_plane, planes, rays: &scratch.rays, targets }, blocked);
    }

    /// Traces a group of coherent rays: alone if it is one, else as a packet.
    fn flush(&self, packet: &Packet, blocked: &mut [bool]) {
        match packet.rays {
            [] => {}
            [(index, ray)] => {
                let target = &packet.targets[*index as usize];
                blocked[*index as usize] =
                    self.occluded_ray(ray, packet.from_plane, &packet.planes[target.plane as usize])
            }
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `avx` is set only where the CPU has AVX2 and FMA (`Accel::build`).
            _ if self.avx => unsafe { self.trace_packet_avx(packet, blocked) },
            _ => self.trace_packet::<BoxPacket, Rays4>(packet, blocked),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn trace_packet_avx(&self, packet: &Packet, blocked: &mut [bool]) {
        self.trace_packet::<super::node::AvxPacket, super::triangle::Rays8>(packet, blocked)
    }

    /// Traces one packet of same-signed segments, setting `blocked` for each one hit.
    #[inline(always)]
    fn trace_packet<P: PacketTest, R: RayGroup>(&self, packet: &Packet, blocked: &mut [bool]) {
        let (from, rays) = (packet.from, packet.rays);
        assert!(!rays.is_empty() && rays.len() <= PACKET, "a packet holds 1 to {PACKET} rays");
        let mut groups = R::packet();
        let mut farthest = 0f32;
        let (mut lo, mut hi) = (Vec3A::INFINITY, Vec3A::NEG_INFINITY);
        let (mut inv_lo, mut inv_hi) = (Vec3A::INFINITY, Vec3A::NEG_INFINITY);
        for (k, (index, ray)) in rays.iter().enumerate() {
            groups.as_mut()[k / R::LANES].set(k % R::LANES, ray);
            let inverse = ray.direction.recip();
            (inv_lo, inv_hi) = (inv_lo.min(inverse), inv_hi.max(inverse));
            farthest = farthest.max(ray.tmax);
            let end = Vec3A::from(packet.targets[*index as usize].point);
            (lo, hi) = (lo.min(end), hi.max(end));
        }
        let (centre, half) = ((lo + hi) * 0.5, (hi - lo) * 0.5);
        // Box distances are measured from `from`, which lies `backoff` ahead of each ray's
        // origin: hits lie in [0, length) from it, and on the segments, within rounding (far
        // below `side_margin`) of their bounds.
        let hull = (lo.min(from) - self.side_margin, hi.max(from) + self.side_margin);
        let boxes = P::new(BoxPacket::new(from, (inv_lo, inv_hi), -2.0 * self.backoff, farthest, hull));
        let groups = &groups.as_ref()[..rays.len().div_ceil(R::LANES)];
        let mut active: u32 = if rays.len() == PACKET { u32::MAX } else { (1 << rays.len()) - 1 };
        self.traverse_any(
            |node| boxes.hit(node) & !node.in_plane(packet.from_plane.label),
            |first, count| {
                // Triangles in the vertex's own plane never block, nor those with the vertex
                // and every light point on one side: neither needs a ray test.
                for (b, block) in self.leaf_blocks(first, count).iter().enumerate() {
                    let skip =
                        self.excluded4(block, packet.from_plane) | block.apart(from, centre, half, self.side_margin);
                    for lane in (0..(count - 4 * b).min(4)).filter(|lane| skip >> lane & 1 == 0) {
                        active = self.block(&block.lane(lane), groups, active, packet, blocked);
                    }
                }
                active == 0
            },
        );
    }

    /// Tests the active rays of a packet against `tri` (not in the vertex's plane: the caller
    /// has dropped those); marks and retires those it blocks. Returns the rays still active.
    #[inline(always)]
    fn block<R: RayGroup>(
        &self,
        tri: &Tri,
        groups: &[R],
        mut active: u32,
        packet: &Packet,
        blocked: &mut [bool],
    ) -> u32 {
        let all = (1u32 << R::LANES) - 1;
        for (group, rays) in groups.iter().enumerate() {
            let live = active >> (R::LANES * group) & all;
            if live == 0 {
                continue;
            }
            let mut hits = rays.hits(tri) & live;
            while hits != 0 {
                let lane = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                let k = R::LANES * group + lane;
                let target = packet.rays[k].0 as usize;
                if !self.excluded(tri, &packet.planes[packet.targets[target].plane as usize]) {
                    blocked[target] = true;
                    active &= !(1 << k);
                }
            }
        }
        active
    }
}
