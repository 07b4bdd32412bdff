//! A top-down, binned surface-area-heuristic builder that makes [`WIDTH`]-wide nodes directly:
//! a node's primitives are split in two by the best binned SAH plane, then the child of most
//! expected visits is split again, until the node has [`WIDTH`] children or none can be split.
//! Each node also tries its largest plane classes as children of their own ([`walls`]) and keeps
//! whichever partition costs less.
//! A set of at most [`LEAF_SIZE`] primitives is one leaf (one or two [`super::triangle::Tri4`]
//! blocks, tested by one eight-lane AVX test); larger sets become inner nodes.
//!
//! The cost of a split counts leaf tests, not primitives (`visits x ceil(count / 8)`), since a
//! leaf costs the same ray test whether it holds one primitive or eight (counting 4-primitive
//! blocks measured no better: `docs/engine-notes.md#leaf-cost`).
//!
//! A side's expected visits ([`VisitWeights`]) are the classical SAH's for rays from outside,
//! its box's surface area, plus a term for the walks' rays, which start on the scene's surfaces:
//! a ray starting inside a box visits it, unless every primitive below it lies in the ray's own
//! plane (a flat subtree, which the traversal culls: `planar.rs`). So a side that is not flat
//! also weighs the area of its primitives, and the builder prefers splits that leave walls in
//! subtrees of their own.

use glam::Vec3A;

/// Primitives per leaf: at most two [`super::triangle::Tri4`] blocks, one AVX register's lanes
/// ([`super::leaf`]).
pub const LEAF_SIZE: usize = 8;
/// Bins per axis of the SAH search.
const BINS: usize = 32;
/// Node depth from which sets are split at their median (into 8 equal children) instead of by
/// SAH, which keeps any tree within `SAH_DEPTH + log8(primitives / 4) + 1` levels and so its
/// traversals within their stack. SAH alone, peeling a few primitives off per level from
/// coordinates spread exponentially, could go deeper; the scenes here stay within 6 levels
/// (the 107,219-patch room's deepest node is at depth 5).
pub const SAH_DEPTH: usize = 24;

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3A,
    pub max: Vec3A,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb { min: Vec3A::INFINITY, max: Vec3A::NEG_INFINITY };

    pub fn union(self, other: Aabb) -> Aabb {
        Aabb { min: self.min.min(other.min), max: self.max.max(other.max) }
    }

    /// Half the surface area (zero when empty).
    pub fn half_area(self) -> f32 {
        let d = (self.max - self.min).max(Vec3A::ZERO);
        d.x * d.y + d.y * d.z + d.z * d.x
    }

    pub fn centre(self) -> Vec3A {
        (self.min + self.max) * 0.5
    }
}

/// A primitive as the builder sees it: its (padded) box, its index in the input, its area and
/// its plane class (`planar.rs`), or [`MIXED`] if it has none.
#[derive(Clone, Copy, Debug)]
pub struct Item {
    pub bounds: Aabb,
    pub index: u32,
    pub area: f32,
    pub class: u32,
}

/// The class of a set whose primitives do not all share one plane class.
pub const MIXED: u32 = u32::MAX;
/// The class of a set of no primitives.
const NO_ITEMS: u32 = u32::MAX - 1;

/// What a set's primitives have in common, folded item by item or bin by bin.
#[derive(Clone, Copy, Debug)]
struct Summary {
    bounds: Aabb,
    /// The primitives' total area.
    area: f32,
    /// Their common plane class, [`MIXED`] or [`NO_ITEMS`].
    class: u32,
    count: usize,
}

impl Summary {
    const EMPTY: Summary = Summary { bounds: Aabb::EMPTY, area: 0.0, class: NO_ITEMS, count: 0 };

    fn of(item: &Item) -> Summary {
        Summary { bounds: item.bounds, area: item.area, class: item.class, count: 1 }
    }

    fn union(self, other: Summary) -> Summary {
        let class = match (self.class, other.class) {
            (NO_ITEMS, c) | (c, NO_ITEMS) => c,
            (a, b) if a == b => a,
            _ => MIXED,
        };
        Summary {
            bounds: self.bounds.union(other.bounds),
            area: self.area + other.area,
            class,
            count: self.count + other.count,
        }
    }

    fn of_items(items: &[Item]) -> Summary {
        items.iter().fold(Summary::EMPTY, |s, item| s.union(Summary::of(item)))
    }
}

/// How much more likely than its share of the parent's surface area a walk ray is to start
/// inside a set that is not flat, per its share of the parent's primitive area. Tuned on node
/// and leaf visits per walk ray (1 to 3 tried; `relight bench`), on the paper room upright,
/// turned and at 107k patches, and the Cornell box.
const ORIGIN_WEIGHT: f32 = 1.5;

/// The expected visits of the sets a node's primitives are split into, up to a common factor:
/// `half_area(box) + [not flat] ORIGIN_WEIGHT area (half_area(parent) / area(parent))`, the
/// first term the chance that a ray from outside hits the box, the second that a ray starting
/// on the parent's surfaces starts on the set's.
#[derive(Clone, Copy)]
struct VisitWeights {
    per_area: f32,
}

impl VisitWeights {
    fn of(parent: &Set) -> VisitWeights {
        let per_area = if parent.area > 0.0 { ORIGIN_WEIGHT * parent.bounds.half_area() / parent.area } else { 0.0 };
        VisitWeights { per_area }
    }

    fn visits(self, bounds: Aabb, area: f32, class: u32) -> f32 {
        bounds.half_area() + if class == MIXED { self.per_area * area } else { 0.0 }
    }

    fn of_set(self, set: &Set) -> f32 {
        self.visits(set.bounds, set.area, set.class)
    }

    /// The SAH cost of a side: its visits times its leaf tests.
    fn cost(self, side: &Summary) -> f32 {
        self.visits(side.bounds, side.area, side.class) * blocks(side.count)
    }

    /// [`VisitWeights::cost`] of a set, from what it already holds.
    fn cost_of_set(self, set: &Set) -> f32 {
        self.of_set(set) * blocks(set.len())
    }
}

/// One child of a node being built: a range of the item array, its bounds, its primitives'
/// area and their common plane class (or [`MIXED`]).
#[derive(Clone, Debug)]
pub struct Set {
    pub range: std::ops::Range<usize>,
    pub bounds: Aabb,
    pub area: f32,
    pub class: u32,
}

impl Set {
    pub fn new(items: &[Item], range: std::ops::Range<usize>) -> Set {
        let Summary { bounds, area, class, .. } = Summary::of_items(&items[range.clone()]);
        Set { range, bounds, area, class }
    }

    pub fn len(&self) -> usize {
        self.range.len()
    }

    pub fn is_leaf(&self) -> bool {
        self.len() <= LEAF_SIZE
    }
}

/// Leaf tests a set of `count` primitives needs as leaves.
fn blocks(count: usize) -> f32 {
    count.div_ceil(LEAF_SIZE) as f32
}

/// The children of the node at `depth` over `set`: at most `width` sets partitioning its range
/// (reordering `items` within it). Splits the splittable child of most expected visits (of most
/// items from [`SAH_DEPTH`] on, so that median splits make the node's children equal) until the
/// node is full, then fills any slots left with halves of its leaves ([`split_leaves`]).
pub fn split_node(items: &mut [Item], set: Set, width: usize, depth: usize) -> Vec<Set> {
    let weights = VisitWeights::of(&set);
    let mut children = if depth >= SAH_DEPTH {
        split_children(items, vec![set], width, true, weights)
    } else {
        // Each candidate reorders the items; the best is built again.
        let walls = walls(items, &set, width - 1);
        let (_, best) = (0..=walls.len())
            .map(|own| {
                let children = with_walls(items, &set, &walls[..own], width, weights);
                (children.iter().map(|c| weights.cost_of_set(c)).sum::<f32>(), own)
            })
            .fold((f32::INFINITY, 0), |best, candidate| if candidate.0 < best.0 { candidate } else { best });
        with_walls(items, &set, &walls[..best], width, weights)
    };
    split_leaves(items, &mut children, width, weights);
    children
}

/// A plane class smaller than this share of a set's primitive area is not tried as a child of
/// its own ([`walls`]): such candidates rarely win, and trying them all multiplies the build
/// time of a finely tessellated scene.
///
/// Greedy binary splits cannot find walls as children of their own: peeling one wall off a room
/// costs more than halving the room, peeling off all of them costs less. The candidates cut the
/// nodes a walk ray visits by a fifth on rooms (measured: `docs/engine-notes.md#walls`).
const WALL_SHARE: f32 = 1.0 / 64.0;

/// The plane classes of `set`'s primitives worth a child of their own: at most `most`, by their
/// area, most first (ties by id), each at least [`WALL_SHARE`] of the set's area.
fn walls(items: &[Item], set: &Set, most: usize) -> Vec<u32> {
    let mut classes: std::collections::BTreeMap<u32, f32> = Default::default();
    for item in items[set.range.clone()].iter().filter(|item| item.class != MIXED) {
        *classes.entry(item.class).or_insert(0.0) += item.area;
    }
    let mut walls: Vec<(u32, f32)> = classes.into_iter().filter(|&(_, area)| area >= WALL_SHARE * set.area).collect();
    walls.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    walls.into_iter().take(most).map(|(class, _)| class).collect()
}

/// `set`'s children: one flat child per class of `walls` and one of the rest, then split by
/// space ([`split_children`]) until there are `width`.
fn with_walls(items: &mut [Item], set: &Set, walls: &[u32], width: usize, weights: VisitWeights) -> Vec<Set> {
    let group = |item: &Item| walls.iter().position(|&c| c == item.class).unwrap_or(walls.len());
    items[set.range.clone()].sort_by_key(group);
    let mut children = Vec::new();
    let mut start = set.range.start;
    while start < set.range.end {
        let first = group(&items[start]);
        let len = items[start..set.range.end].iter().take_while(|item| group(item) == first).count();
        children.push(Set::new(items, start..start + len));
        start += len;
    }
    split_children(items, children, width, false, weights)
}

/// Splits the splittable set of most expected visits among `children` until there are `width`.
fn split_children(
    items: &mut [Item],
    mut children: Vec<Set>,
    width: usize,
    median: bool,
    weights: VisitWeights,
) -> Vec<Set> {
    while children.len() < width {
        let priority = |c: &Set| if median { c.len() as f32 } else { weights.of_set(c) };
        let widest = children
            .iter()
            .enumerate()
            .filter(|(_, c)| !c.is_leaf())
            .max_by(|a, b| priority(a.1).total_cmp(&priority(b.1)))
            .map(|(i, _)| i);
        let Some(i) = widest else { break };
        let (left, right) = if median { split_median(items, &children[i]) } else { split(items, &children[i]) };
        children.splice(i..=i, [left, right]);
    }
    children
}

/// Fills the free slots of a node whose children are all leaves by splitting its leaves, most
/// visited first, wherever the SAH split's two halves have fewer expected visits in sum than
/// the leaf. A ray tests a node's [`WIDTH`](super::node::WIDTH) slots at once, used or not, so
/// such a split costs no node test and saves leaf tests (`docs/engine-notes.md#split-leaves`).
fn split_leaves(items: &mut [Item], children: &mut Vec<Set>, width: usize, weights: VisitWeights) {
    // Leaves found not worth splitting; a refused split only reorders the leaf's own items.
    let mut kept = vec![false; children.len()];
    while children.len() < width {
        let most_visited = (0..children.len())
            .filter(|&i| children[i].len() >= 2 && !kept[i])
            .max_by(|&a, &b| weights.of_set(&children[a]).total_cmp(&weights.of_set(&children[b])));
        let Some(i) = most_visited else { return };
        let (left, right) = split(items, &children[i]);
        if weights.of_set(&left) + weights.of_set(&right) < weights.of_set(&children[i]) {
            children.splice(i..=i, [left, right]);
            kept.insert(i, false);
        } else {
            kept[i] = true;
        }
    }
}

/// The bounds of the centres of a set's items.
fn centroid_bounds(items: &[Item]) -> Aabb {
    items.iter().fold(Aabb::EMPTY, |b, item| Aabb {
        min: b.min.min(item.bounds.centre()),
        max: b.max.max(item.bounds.centre()),
    })
}

/// Splits a set of at least two items in halves by their centres along the axis where those
/// spread most (ties by index, so the split is the same on every run).
fn split_median(items: &mut [Item], set: &Set) -> (Set, Set) {
    let range = set.range.clone();
    let extent = {
        let c = centroid_bounds(&items[range.clone()]);
        c.max - c.min
    };
    let axis = if extent.x >= extent.y && extent.x >= extent.z {
        0
    } else if extent.y >= extent.z {
        1
    } else {
        2
    };
    items[range.clone()]
        .sort_by(|a, b| a.bounds.centre()[axis].total_cmp(&b.bounds.centre()[axis]).then(a.index.cmp(&b.index)));
    let middle = range.start + range.len() / 2;
    (Set::new(items, range.start..middle), Set::new(items, middle..range.end))
}

/// Splits a set of more than one item in two non-empty sets by the least-cost binned SAH plane
/// over the three axes of its centroids' bounds, or at the median index when every centroid
/// coincides.
fn split(items: &mut [Item], set: &Set) -> (Set, Set) {
    let range = set.range.clone();
    assert!(range.len() >= 2, "splitting a set of {} items", range.len());
    let centroids = centroid_bounds(&items[range.clone()]);
    let extent = centroids.max - centroids.min;
    let weights = VisitWeights::of(set);
    let mut best: Option<(f32, usize, usize)> = None; // (cost, axis, bins on the left)
    for axis in 0..3 {
        // (Also skips a NaN extent; scenes are validated finite.)
        if extent[axis].is_nan() || extent[axis] <= 0.0 {
            continue;
        }
        let bin_of = |item: &Item| bin(item.bounds.centre()[axis], centroids.min[axis], extent[axis]);
        let mut bins = [Summary::EMPTY; BINS];
        for item in &items[range.clone()] {
            let b = bin_of(item);
            bins[b] = bins[b].union(Summary::of(item));
        }
        // Right-to-left sweep: the cost of the right side of every plane.
        let mut right_cost = [0f32; BINS];
        let mut right = Summary::EMPTY;
        for b in (1..BINS).rev() {
            right = right.union(bins[b]);
            right_cost[b] = weights.cost(&right);
        }
        let mut left = Summary::EMPTY;
        for b in 0..BINS - 1 {
            left = left.union(bins[b]);
            if left.count == 0 || left.count == range.len() {
                continue;
            }
            let cost = weights.cost(&left) + right_cost[b + 1];
            if best.is_none_or(|(c, _, _)| cost < c) {
                best = Some((cost, axis, b + 1));
            }
        }
    }
    let middle = match best {
        Some((_, axis, left_bins)) => {
            let slice = &mut items[range.clone()];
            let left =
                partition(slice, |item| bin(item.bounds.centre()[axis], centroids.min[axis], extent[axis]) < left_bins);
            range.start + left
        }
        None => range.start + range.len() / 2,
    };
    (Set::new(items, range.start..middle), Set::new(items, middle..range.end))
}

/// The bin of centroid coordinate `c` over `[min, min + extent]`.
#[inline]
fn bin(c: f32, min: f32, extent: f32) -> usize {
    (((c - min) / extent * BINS as f32) as usize).min(BINS - 1)
}

/// Moves the items satisfying `left` to the front, keeping both sides in their order (so the
/// build does not depend on how a sort breaks ties); returns how many went left.
fn partition(items: &mut [Item], left: impl Fn(&Item) -> bool) -> usize {
    // The left ones move forward in place; the right ones wait in a buffer.
    let mut right = Vec::new();
    let mut count = 0;
    for i in 0..items.len() {
        let item = items[i];
        if left(&item) {
            items[count] = item;
            count += 1;
        } else {
            right.push(item);
        }
    }
    items[count..].copy_from_slice(&right);
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item(x: f32, index: u32) -> Item {
        Item {
            bounds: Aabb { min: Vec3A::new(x, 0.0, 0.0), max: Vec3A::new(x + 1.0, 1.0, 0.0) },
            index,
            area: 1.0,
            class: MIXED,
        }
    }

    #[test]
    fn splits_partition_the_set_into_at_most_width_children() {
        let mut items: Vec<Item> = (0..100).map(|i| item((i * 37 % 100) as f32, i)).collect();
        let set = Set::new(&items, 0..100);
        let children = split_node(&mut items, set, 8, 0);
        assert_eq!(children.len(), 8);
        assert_eq!(children.iter().map(Set::len).sum::<usize>(), 100);
        for pair in children.windows(2) {
            assert_eq!(pair[0].range.end, pair[1].range.start);
        }
        let mut seen: Vec<u32> = items.iter().map(|i| i.index).collect();
        seen.sort();
        assert!(seen.iter().copied().eq(0..100));
    }

    #[test]
    fn deep_nodes_split_into_equal_children() {
        let mut items: Vec<Item> = (0..64).map(|i| item(1.1f32.powi(i), i as u32)).collect();
        let set = Set::new(&items, 0..64);
        let children = split_node(&mut items, set, 8, SAH_DEPTH);
        assert!(children.iter().all(|c| c.len() == 8), "{:?}", children.iter().map(Set::len).collect::<Vec<_>>());
    }

    #[test]
    fn coincident_centroids_split_at_the_median() {
        let mut items: Vec<Item> = (0..17).map(|i| item(0.0, i)).collect();
        let children = {
            let set = Set::new(&items, 0..17);
            split_node(&mut items, set, 8, 0)
        };
        assert!(children.iter().all(Set::is_leaf));
        assert_eq!(children.iter().map(Set::len).sum::<usize>(), 17);
    }

    #[test]
    fn free_slots_split_leaves_whose_halves_are_smaller() {
        // Three leaves of two far-apart pairs each, and one of four items in one spot: a node of
        // eight slots splits each pair leaf (two small boxes instead of one long one) and keeps
        // the coincident one, whose halves would be as large as it.
        let mut items: Vec<Item> = (0..6).map(|i| item((i / 2 * 100 + i % 2 * 50) as f32, i)).collect();
        items.extend((6..10).map(|i| item(1000.0, i)));
        let mut children = vec![Set::new(&items, 0..2), Set::new(&items, 2..4), Set::new(&items, 4..6)];
        children.push(Set::new(&items, 6..10));
        split_leaves(&mut items, &mut children, 8, VisitWeights { per_area: 0.0 });
        assert_eq!(children.iter().map(Set::len).collect::<Vec<_>>(), [1, 1, 1, 1, 1, 1, 4]);
        for pair in children.windows(2) {
            assert_eq!(pair[0].range.end, pair[1].range.start);
        }
        // With two slots free, only the largest leaf is split.
        let mut items: Vec<Item> =
            (0..4).map(|i| item((i / 2 * 100 + i % 2 * (10 + 40 * (i / 2))) as f32, i)).collect();
        let mut children = vec![Set::new(&items, 0..2), Set::new(&items, 2..4)];
        split_leaves(&mut items, &mut children, 3, VisitWeights { per_area: 0.0 });
        assert_eq!(children.iter().map(Set::len).collect::<Vec<_>>(), [2, 1, 1]);
    }

    /// A floor and a ceiling 0.1 above it, eight unit cells each: by box area alone the best cut
    /// is across both (two boxes of 4 x 1 x 0.1), but a ray starting on a cell visits a mixed
    /// box, so with plane classes the split keeps each plane in a flat set of its own.
    #[test]
    fn splits_keep_planes_apart_where_rays_start_on_them() {
        let cell = |x: usize, y: f32, class: u32| Item {
            bounds: Aabb { min: Vec3A::new(x as f32, y, 0.0), max: Vec3A::new(x as f32 + 1.0, y, 1.0) },
            index: (x + 8 * class as usize) as u32,
            area: 1.0,
            class,
        };
        let room = |classes: [u32; 2]| -> Vec<Item> {
            (0..8).map(|x| cell(x, 0.0, classes[0])).chain((0..8).map(|x| cell(x, 0.1, classes[1]))).collect()
        };
        let mut items = room([0, 1]);
        let set = Set::new(&items, 0..16);
        assert_eq!(set.class, MIXED);
        let (a, b) = split(&mut items, &set);
        assert_eq!((a.class, b.class, a.len(), b.len()), (0, 1, 8, 8));
        // Without classes (no cull to gain), the same cells are cut across.
        let mut items = room([MIXED, MIXED]);
        let set = Set::new(&items, 0..16);
        let (a, b) = split(&mut items, &set);
        assert!(a.bounds.max.x <= 4.0 && b.bounds.min.x >= 4.0, "{a:?} {b:?}");
    }

    /// The six walls of a unit box, 4 x 4 cells each, and a block of 64 cells of no class in its
    /// middle: no child of the root mixes a wall with another or with the block (a ray leaving
    /// a wall then culls all of its wall's cells in that child at once).
    #[test]
    fn a_room_s_walls_are_children_of_their_own() {
        let mut items = Vec::new();
        for wall in 0..6u32 {
            let (axis, side) = ((wall / 2) as usize, (wall % 2) as f32);
            for cell in 0..16 {
                let (u, v) = ((cell % 4) as f32 * 0.25, (cell / 4) as f32 * 0.25);
                let mut min = Vec3A::splat(side);
                min[(axis + 1) % 3] = u;
                min[(axis + 2) % 3] = v;
                let mut max = min + Vec3A::splat(0.25);
                max[axis] = side;
                items.push(Item { bounds: Aabb { min, max }, index: items.len() as u32, area: 0.0625, class: wall });
            }
        }
        for cell in 0..64 {
            let min = Vec3A::new(
                0.4 + (cell % 4) as f32 * 0.05,
                0.4 + (cell / 4 % 4) as f32 * 0.05,
                0.4 + (cell / 16) as f32 * 0.05,
            );
            items.push(Item {
                bounds: Aabb { min, max: min + 0.05 },
                index: items.len() as u32,
                area: 0.0025,
                class: MIXED,
            });
        }
        let set = Set::new(&items, 0..items.len());
        let children = split_node(&mut items, set, 8, 0);
        assert_eq!(children.len(), 8);
        for child in &children {
            let block = items[child.range.clone()].iter().all(|item| item.class == MIXED);
            assert!(child.class != MIXED || block, "a child mixes walls: {child:?}");
        }
    }

    #[test]
    fn a_row_splits_between_its_halves() {
        // Two clusters far apart: the first split separates them.
        let mut items: Vec<Item> = (0..16).map(|i| item(if i < 8 { i as f32 } else { 100.0 + i as f32 }, i)).collect();
        let children = {
            let set = Set::new(&items, 0..16);
            split_node(&mut items, set, 2, 0)
        };
        assert_eq!(children.len(), 2);
        assert!(children.iter().all(|c| c.len() == 8));
    }
}
