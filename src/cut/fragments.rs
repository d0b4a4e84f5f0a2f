//! The body's connected pieces after a cut: a bounded local check that no piece split, else a
//! full labelling pass.

use super::Fragment;
use crate::math::Real;
use crate::model::{EfgModel, NO_INDEX};

impl<T: Real> EfgModel<T> {
    /// Whether, for every group, all its nodes are still connected to each other through active
    /// points, found by a breadth-first search from each group's first node, bounded to
    /// `LOCAL_SEARCH` nodes a group. If so, no connected piece was split: every old path
    /// through a rewritten row can be rerouted. `false` means "not shown", and the caller runs
    /// the full pass.
    ///
    /// The searches also stop once, together, they have read half as many point rows as the
    /// full pass reads (every point once), so a cut costs at most 1.5 full passes here. Each
    /// search expands a point once (all its nodes are seen from it at once) and marks what it
    /// saw in stamp arrays, not hash sets: with a hash set per group and every point expanded
    /// from each of its nodes, this check cost 53 ms on a stroke through the 90k-node torus
    /// where the full pass costs 2.7 ms.
    pub(super) fn rows_still_connected(&mut self, groups: &[Vec<u32>]) -> bool {
        const LOCAL_SEARCH: usize = 4096;
        if self.fragment_of.len() != self.node_count() {
            return false;
        }
        let groups: Vec<&Vec<u32>> = groups.iter().filter(|g| g.len() > 1).collect();
        if groups.is_empty() {
            return true;
        }
        let cap = self.point_nodes.capacity();
        let mut budget = self.point_count() / 2;
        // stamps: `node_seen[n] == s` / `point_seen[p] == s` while searching for group s - 1;
        // `member[n] == s` marks that group's nodes
        let mut node_seen = vec![0u32; self.node_count()];
        let mut member = vec![0u32; self.node_count()];
        let mut point_seen = vec![0u32; self.point_count()];
        let mut queue: std::collections::VecDeque<u32> = std::collections::VecDeque::new();
        for (g, group) in groups.iter().enumerate() {
            let stamp = g as u32 + 1;
            let start = group[0];
            member[start as usize] = stamp;
            let mut missing = 0usize;
            for &n in group.iter() {
                if member[n as usize] != stamp {
                    member[n as usize] = stamp;
                    missing += 1;
                }
            }
            queue.clear();
            node_seen[start as usize] = stamp;
            queue.push_back(start);
            let mut seen = 1usize;
            while missing > 0 {
                let Some(n) = queue.pop_front() else { return false };
                if seen > LOCAL_SEARCH {
                    return false;
                }
                for &slot in self.node_slots.row(n as usize) {
                    let p = slot as usize / cap;
                    if point_seen[p] == stamp {
                        continue;
                    }
                    point_seen[p] = stamp;
                    if budget == 0 {
                        return false;
                    }
                    budget -= 1;
                    for &m in self.point_nodes.row(p) {
                        if node_seen[m as usize] != stamp {
                            node_seen[m as usize] = stamp;
                            seen += 1;
                            missing -= usize::from(member[m as usize] == stamp);
                            queue.push_back(m);
                        }
                    }
                }
            }
        }
        true
    }

    /// Fragments from the node labels of the last full pass (the topology did not split since).
    pub(super) fn fragments_from_labels(&self) -> Vec<Fragment> {
        let count = self.fragment_of.iter().filter(|&&l| l != NO_INDEX).map(|&l| l as usize + 1).max().unwrap_or(0);
        let mut nodes: Vec<Vec<u32>> = vec![Vec::new(); count];
        let mut mass = vec![0.0f64; count];
        let (mut points, mut volume) = (vec![0usize; count], vec![0.0f64; count]);
        for (n, &l) in self.fragment_of.iter().enumerate() {
            if l != NO_INDEX && !self.node_dropped[n] && self.node_slots.len(n) > 0 {
                nodes[l as usize].push(n as u32);
                mass[l as usize] += self.mass[n].to_f64();
            }
        }
        for p in 0..self.point_count() {
            if let Some(&first) = self.point_nodes.row(p).first() {
                let l = self.fragment_of[first as usize];
                if l != NO_INDEX {
                    points[l as usize] += 1;
                    volume[l as usize] += self.point_volume[p].to_f64();
                }
            }
        }
        nodes
            .into_iter()
            .enumerate()
            .filter(|(_, n)| !n.is_empty())
            .map(|(l, n)| Fragment { nodes: n.into(), points: points[l], mass: mass[l], volume: volume[l] })
            .collect()
    }

    /// The connected piece node `n` is in, as a label: two nodes with the same label are in the
    /// same piece (as of the last cut; a body never cut is one piece, label 0). `None` for a node
    /// that is dropped, used by no point, or out of range.
    pub fn fragment_label(&self, n: usize) -> Option<u32> {
        if n >= self.node_count() || self.node_dropped[n] || self.node_slots.len(n) == 0 {
            return None;
        }
        if self.fragment_of.len() != self.node_count() {
            return Some(0);
        }
        Some(self.fragment_of[n]).filter(|&l| l != NO_INDEX)
    }

    /// The connected pieces of the body (nodes joined through active points), largest first;
    /// dropped nodes are not in any. Also records each node's piece for the incremental check.
    pub fn fragments(&mut self) -> Vec<Fragment> {
        let nn = self.node_count();
        let mut sets = crate::math::UnionFind::new(nn);
        for p in 0..self.point_count() {
            let row = self.point_nodes.row(p);
            let Some(&first) = row.first() else { continue };
            let mut a = first;
            for &n in &row[1..] {
                a = sets.union(a, n);
            }
        }
        // Order pieces by size (largest first), ties by smallest node: deterministic.
        let mut roots: Vec<(u32, u32)> = Vec::new(); // (root, smallest node)
        let mut label = vec![NO_INDEX; nn];
        for n in 0..nn {
            if self.node_dropped[n] || self.node_slots.len(n) == 0 {
                continue;
            }
            let r = sets.find(n as u32) as usize;
            if label[r] == NO_INDEX {
                label[r] = roots.len() as u32;
                roots.push((r as u32, n as u32));
            }
        }
        let mut order: Vec<usize> = (0..roots.len()).collect();
        order.sort_by(|&a, &b| sets.size(roots[b].0).cmp(&sets.size(roots[a].0)).then(roots[a].1.cmp(&roots[b].1)));
        let mut rank = vec![0u32; roots.len()];
        for (i, &o) in order.iter().enumerate() {
            rank[o] = i as u32;
        }
        self.fragment_of = (0..nn)
            .map(|n| {
                if self.node_dropped[n] || self.node_slots.len(n) == 0 {
                    NO_INDEX
                } else {
                    rank[label[sets.find(n as u32) as usize] as usize]
                }
            })
            .collect();
        let out = self.fragments_from_labels();
        self.fragment_cache = out.clone();
        out
    }
}
