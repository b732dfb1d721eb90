//! Chipmunk 7.0.3's broad phase, `cpBBTree.c` (with the `cpHashSet.c` leaf iteration order), for
//! the 7 Push-T shapes.
//!
//! It matters for fidelity because it fixes the ORDER in which shape pairs are collided, which is
//! the order of `space->arbiters` and therefore of the Gauss–Seidel impulse sweeps (a block pinned
//! between the agent and a wall converges differently depending on which contact is solved
//! first), and because each tree pair caches the GJK starting simplex (`cpCollisionID`).
//!
//! * Leaves hold "fat" boxes: the shape's box grown by 10% of its size on each side and by
//!   `0.1·v` along the body velocity (`GetBB` with the space's `ShapeVelocityFunc`).
//! * `ReindexQuery` (once per step): for each dynamic leaf in hash-set order, if the shape's box
//!   left its fat box, remove and re-insert it (area heuristic `SubtreeInsert`), clear its pairs
//!   and stamp it. Then `MarkSubtree` walks the tree (A before B): a re-inserted leaf queries the
//!   static tree, then its siblings up the tree (creating pairs); any other leaf replays its
//!   pair list, passing each pair's cached collision id.
//! * Pair lists are doubly linked "threads", newest first (`PairInsert`).
//!
//! Shapes are numbered as gym-pusht adds them: walls 0–3 (static tree), agent circle 4, bar 5,
//! stem 6 (dynamic tree); Chipmunk gives the same numbers as hash ids.
use super::vec2::{fmax, fmin, V, BB};

/// One callback of the reindex query: collide shapes `a`, `b` starting from the collision id of
/// tree pair `pair` (`None`: a fresh query with id 0 whose result is not cached).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Call {
    pub a: usize,
    pub b: usize,
    pub pair: Option<usize>,
}

#[derive(Clone, Copy, Debug)]
struct Node {
    obj: Option<usize>,
    bb: BB,
    parent: Option<usize>,
    a: usize,
    b: usize,
    stamp: u64,
    pairs: Option<usize>,
}

#[derive(Clone, Copy, Debug)]
struct Thread {
    prev: Option<usize>,
    leaf: usize,
    next: Option<usize>,
}

#[derive(Clone, Copy, Debug)]
struct Pair {
    a: Thread,
    b: Thread,
    id: u32,
}

/// Number of shapes.
pub const N_SHAPES: usize = 7;
/// First dynamic shape id.
const FIRST_DYNAMIC: usize = 4;
/// `cpHashSetNew(0)` has 5 bins; 3 dynamic leaves never trigger a resize.
const HASH_BINS: usize = 5;
/// The C float `0.1f` used by `GetBB`.
const COEF: f64 = 0.10000000149011612;

/// The static and dynamic trees of a space (they share one node/pair arena, as the pairs between
/// them live in both leaves' lists).
#[derive(Clone, Debug)]
pub struct BBTrees {
    nodes: Vec<Node>,
    free_nodes: Vec<usize>,
    pairs: Vec<Pair>,
    free_pairs: Vec<usize>,
    static_root: Option<usize>,
    root: Option<usize>,
    stamp: u64,
    leaf_of: [usize; N_SHAPES],
    /// Dynamic leaves in `cpHashSetEach` order.
    hash_order: Vec<usize>,
}

#[inline]
fn merge(a: &BB, b: &BB) -> BB {
    BB { l: fmin(a.l, b.l), b: fmin(a.b, b.b), r: fmax(a.r, b.r), t: fmax(a.t, b.t) }
}
#[inline]
fn area(a: &BB) -> f64 {
    (a.r - a.l) * (a.t - a.b)
}
#[inline]
fn merged_area(a: &BB, b: &BB) -> f64 {
    (fmax(a.r, b.r) - fmin(a.l, b.l)) * (fmax(a.t, b.t) - fmin(a.b, b.b))
}
/// `cpBBProximity`: the L1 distance between the boxes' centres, doubled.
#[inline]
fn proximity(a: &BB, b: &BB) -> f64 {
    (a.l + a.r - b.l - b.r).abs() + (a.b + a.t - b.b - b.t).abs()
}
#[inline]
fn contains(bb: &BB, o: &BB) -> bool {
    bb.l <= o.l && bb.r >= o.r && bb.b <= o.b && bb.t >= o.t
}

/// `GetBB` with the velocity function.
pub fn fat_bb(bb: &BB, v: V) -> BB {
    let x = (bb.r - bb.l) * COEF;
    let y = (bb.t - bb.b) * COEF;
    let v = v.mult(COEF);
    BB { l: bb.l + fmin(-x, v.x), b: bb.b + fmin(-y, v.y), r: bb.r + fmax(x, v.x), t: bb.t + fmax(y, v.y) }
}

impl BBTrees {
    /// Builds both trees as `cpSpaceAddShape` does for gym-pusht's `_setup`: the four walls into
    /// the static tree, then agent, bar and stem into the dynamic tree (at their `_setup` boxes,
    /// velocities zero).
    pub fn new(bbs: &[BB; N_SHAPES]) -> BBTrees {
        let mut t = BBTrees {
            nodes: Vec::with_capacity(16),
            free_nodes: Vec::new(),
            pairs: Vec::with_capacity(16),
            free_pairs: Vec::new(),
            static_root: None,
            root: None,
            stamp: 0,
            leaf_of: [0; N_SHAPES],
            hash_order: Vec::new(),
        };
        for (obj, bb) in bbs.iter().enumerate().take(FIRST_DYNAMIC) {
            let leaf = t.leaf_new(obj, *bb);
            t.static_root = Some(t.subtree_insert(t.static_root, leaf));
            t.nodes[leaf].stamp = t.stamp;
            // LeafAddPairs: query the (still empty) dynamic tree.
            if let Some(r) = t.root {
                let mut calls = Vec::new();
                t.mark_leaf_query(r, leaf, true, &mut calls);
            }
            t.stamp += 1;
        }
        for (obj, bb) in bbs.iter().enumerate().skip(FIRST_DYNAMIC) {
            let leaf = t.leaf_new(obj, fat_bb(bb, V::ZERO));
            t.root = Some(t.subtree_insert(t.root, leaf));
            t.nodes[leaf].stamp = t.stamp;
            let mut calls = Vec::new();
            t.mark_leaf(leaf, &mut calls);
            t.stamp += 1;
        }
        // cpHashSetEach: bins in index order (hash % 5), newest first within a bin.
        let mut order: Vec<usize> = Vec::new();
        for bin in 0..HASH_BINS {
            let mut in_bin: Vec<usize> = (FIRST_DYNAMIC..N_SHAPES).filter(|&o| o % HASH_BINS == bin).collect();
            in_bin.reverse();
            order.extend(in_bin);
        }
        t.hash_order = order;
        t
    }

    fn leaf_new(&mut self, obj: usize, bb: BB) -> usize {
        let n = Node { obj: Some(obj), bb, parent: None, a: 0, b: 0, stamp: 0, pairs: None };
        let id = self.alloc_node(n);
        self.leaf_of[obj] = id;
        id
    }

    fn alloc_node(&mut self, n: Node) -> usize {
        if let Some(i) = self.free_nodes.pop() {
            self.nodes[i] = n;
            i
        } else {
            self.nodes.push(n);
            self.nodes.len() - 1
        }
    }

    fn is_leaf(&self, n: usize) -> bool {
        self.nodes[n].obj.is_some()
    }

    fn set_a(&mut self, node: usize, value: usize) {
        self.nodes[node].a = value;
        self.nodes[value].parent = Some(node);
    }
    fn set_b(&mut self, node: usize, value: usize) {
        self.nodes[node].b = value;
        self.nodes[value].parent = Some(node);
    }

    fn node_new(&mut self, a: usize, b: usize) -> usize {
        let bb = merge(&self.nodes[a].bb, &self.nodes[b].bb);
        let n = self.alloc_node(Node { obj: None, bb, parent: None, a, b, stamp: 0, pairs: None });
        self.set_a(n, a);
        self.set_b(n, b);
        n
    }

    fn other(&self, node: usize, child: usize) -> usize {
        if self.nodes[node].a == child {
            self.nodes[node].b
        } else {
            self.nodes[node].a
        }
    }

    fn replace_child(&mut self, parent: usize, child: usize, value: usize) {
        if self.nodes[parent].a == child {
            self.free_nodes.push(self.nodes[parent].a);
            self.set_a(parent, value);
        } else {
            self.free_nodes.push(self.nodes[parent].b);
            self.set_b(parent, value);
        }
        let mut node = Some(parent);
        while let Some(n) = node {
            let (a, b) = (self.nodes[n].a, self.nodes[n].b);
            self.nodes[n].bb = merge(&self.nodes[a].bb, &self.nodes[b].bb);
            node = self.nodes[n].parent;
        }
    }

    fn subtree_insert(&mut self, subtree: Option<usize>, leaf: usize) -> usize {
        let Some(s) = subtree else { return leaf };
        if self.is_leaf(s) {
            return self.node_new(leaf, s);
        }
        let (a, b) = (self.nodes[s].a, self.nodes[s].b);
        let lbb = self.nodes[leaf].bb;
        let mut cost_a = area(&self.nodes[b].bb) + merged_area(&self.nodes[a].bb, &lbb);
        let mut cost_b = area(&self.nodes[a].bb) + merged_area(&self.nodes[b].bb, &lbb);
        // Chipmunk 7.0.3 (pymunk's build) breaks an exact tie by proximity; later Chipmunk
        // masters dropped this. Ties are common here: a small leaf inside both children's boxes
        // makes both costs area(A) + area(B). Found by the differential tests (docs/PUSHT.md).
        if cost_a == cost_b {
            cost_a = proximity(&self.nodes[a].bb, &lbb);
            cost_b = proximity(&self.nodes[b].bb, &lbb);
        }
        if cost_b < cost_a {
            let nb = self.subtree_insert(Some(b), leaf);
            self.set_b(s, nb);
        } else {
            let na = self.subtree_insert(Some(a), leaf);
            self.set_a(s, na);
        }
        self.nodes[s].bb = merge(&self.nodes[s].bb, &lbb);
        s
    }

    fn subtree_remove(&mut self, subtree: usize, leaf: usize) -> Option<usize> {
        if leaf == subtree {
            return None;
        }
        let parent = self.nodes[leaf].parent?;
        if parent == subtree {
            let other = self.other(subtree, leaf);
            self.nodes[other].parent = self.nodes[subtree].parent;
            self.free_nodes.push(subtree);
            Some(other)
        } else {
            let grand = self.nodes[parent].parent?;
            let other = self.other(parent, leaf);
            self.replace_child(grand, parent, other);
            Some(subtree)
        }
    }

    fn pair_insert(&mut self, a: usize, b: usize) {
        let next_a = self.nodes[a].pairs;
        let next_b = self.nodes[b].pairs;
        let pair = Pair { a: Thread { prev: None, leaf: a, next: next_a }, b: Thread { prev: None, leaf: b, next: next_b }, id: 0 };
        let p = if let Some(i) = self.free_pairs.pop() {
            self.pairs[i] = pair;
            i
        } else {
            self.pairs.push(pair);
            self.pairs.len() - 1
        };
        if let Some(na) = next_a {
            if self.pairs[na].a.leaf == a {
                self.pairs[na].a.prev = Some(p);
            } else {
                self.pairs[na].b.prev = Some(p);
            }
        }
        if let Some(nb) = next_b {
            if self.pairs[nb].a.leaf == b {
                self.pairs[nb].a.prev = Some(p);
            } else {
                self.pairs[nb].b.prev = Some(p);
            }
        }
        self.nodes[a].pairs = Some(p);
        self.nodes[b].pairs = Some(p);
    }

    fn thread_unlink(&mut self, t: Thread) {
        if let Some(next) = t.next {
            if self.pairs[next].a.leaf == t.leaf {
                self.pairs[next].a.prev = t.prev;
            } else {
                self.pairs[next].b.prev = t.prev;
            }
        }
        if let Some(prev) = t.prev {
            if self.pairs[prev].a.leaf == t.leaf {
                self.pairs[prev].a.next = t.next;
            } else {
                self.pairs[prev].b.next = t.next;
            }
        } else {
            self.nodes[t.leaf].pairs = t.next;
        }
    }

    fn pairs_clear(&mut self, leaf: usize) {
        let mut pair = self.nodes[leaf].pairs;
        self.nodes[leaf].pairs = None;
        while let Some(p) = pair {
            let pr = self.pairs[p];
            if pr.a.leaf == leaf {
                self.thread_unlink(pr.b);
                self.free_pairs.push(p);
                pair = pr.a.next;
            } else {
                self.thread_unlink(pr.a);
                self.free_pairs.push(p);
                pair = pr.b.next;
            }
        }
    }

    fn mark_leaf_query(&mut self, subtree: usize, leaf: usize, left: bool, calls: &mut Vec<Call>) {
        if !self.nodes[leaf].bb.intersects(&self.nodes[subtree].bb) {
            return;
        }
        if let Some(obj) = self.nodes[subtree].obj {
            if left {
                self.pair_insert(leaf, subtree);
            } else {
                if self.nodes[subtree].stamp < self.nodes[leaf].stamp {
                    self.pair_insert(subtree, leaf);
                }
                if let Some(lo) = self.nodes[leaf].obj {
                    calls.push(Call { a: lo, b: obj, pair: None });
                }
            }
        } else {
            let (a, b) = (self.nodes[subtree].a, self.nodes[subtree].b);
            self.mark_leaf_query(a, leaf, left, calls);
            self.mark_leaf_query(b, leaf, left, calls);
        }
    }

    fn mark_leaf(&mut self, leaf: usize, calls: &mut Vec<Call>) {
        if self.nodes[leaf].stamp == self.stamp {
            if let Some(sr) = self.static_root {
                self.mark_leaf_query(sr, leaf, false, calls);
            }
            let mut node = leaf;
            while let Some(parent) = self.nodes[node].parent {
                if self.nodes[parent].a == node {
                    let b = self.nodes[parent].b;
                    self.mark_leaf_query(b, leaf, true, calls);
                } else {
                    let a = self.nodes[parent].a;
                    self.mark_leaf_query(a, leaf, false, calls);
                }
                node = parent;
            }
        } else {
            let mut pair = self.nodes[leaf].pairs;
            while let Some(p) = pair {
                let pr = self.pairs[p];
                if pr.b.leaf == leaf {
                    if let (Some(a), Some(b)) = (self.nodes[pr.a.leaf].obj, self.nodes[leaf].obj) {
                        calls.push(Call { a, b, pair: Some(p) });
                    }
                    pair = pr.b.next;
                } else {
                    pair = pr.a.next;
                }
            }
        }
    }

    fn mark_subtree(&mut self, subtree: usize, calls: &mut Vec<Call>) {
        if self.is_leaf(subtree) {
            self.mark_leaf(subtree, calls);
        } else {
            let (a, b) = (self.nodes[subtree].a, self.nodes[subtree].b);
            self.mark_subtree(a, calls);
            self.mark_subtree(b, calls);
        }
    }

    /// `cpBBTreeReindexQuery`: updates the dynamic leaves from the shapes' boxes `bbs` and body
    /// velocities `vels`, and appends the collision callbacks, in Chipmunk's order, to `calls`.
    pub fn reindex_query(&mut self, bbs: &[BB; N_SHAPES], vels: &[V; N_SHAPES], calls: &mut Vec<Call>) {
        let Some(_) = self.root else { return };
        for k in 0..self.hash_order.len() {
            let obj = self.hash_order[k];
            let leaf = self.leaf_of[obj];
            if !contains(&self.nodes[leaf].bb, &bbs[obj]) {
                self.nodes[leaf].bb = fat_bb(&bbs[obj], vels[obj]);
                if let Some(root) = self.root {
                    let r = self.subtree_remove(root, leaf);
                    self.root = Some(self.subtree_insert(r, leaf));
                }
                self.pairs_clear(leaf);
                self.nodes[leaf].stamp = self.stamp;
            }
        }
        if let Some(root) = self.root {
            self.mark_subtree(root, calls);
        }
        self.stamp += 1;
    }

    /// The shapes whose leaves the last reindex re-inserted, in hash-set order (diagnostics): the
    /// leaves it stamped, since a reindex stamps exactly those and then advances the stamp.
    pub fn reinserted(&self) -> Vec<usize> {
        self.hash_order.iter().copied().filter(|&o| self.nodes[self.leaf_of[o]].stamp + 1 == self.stamp).collect()
    }

    /// The dynamic tree as an s-expression, A before B: `(shape s<stamp> [l b r t])` per leaf,
    /// `[A B]` per node (the layout `python/pusht_diff_record.py --trace` reads from Chipmunk).
    pub fn dump(&self) -> String {
        fn node(t: &BBTrees, n: usize) -> String {
            let nd = &t.nodes[n];
            match nd.obj {
                Some(o) => format!("({o} s{} [{:?} {:?} {:?} {:?}])", nd.stamp, nd.bb.l, nd.bb.b, nd.bb.r, nd.bb.t),
                None => format!("[{} {}]", node(t, nd.a), node(t, nd.b)),
            }
        }
        self.root.map_or(String::new(), |r| node(self, r))
    }

    /// The cached collision id of a tree pair.
    pub fn pair_id(&self, pair: usize) -> u32 {
        self.pairs[pair].id
    }

    /// Stores the collision id returned for a tree pair.
    pub fn set_pair_id(&mut self, pair: usize, id: u32) {
        self.pairs[pair].id = id;
    }
}
