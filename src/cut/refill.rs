//! A row a cut left ill-posed: refilled with the nearest visible nodes, its support grown to
//! reach them, and rewritten in place.

use glam::DVec3;

use super::CutSettings;
use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::EfgModel;
use crate::model::mls::shape_functions;

impl<T: Real> EfgModel<T> {
    /// MLS of `nodes` at point `p` with support `support`; `None` if not well posed.
    pub(super) fn try_mls(&self, p: usize, nodes: &[u32], support: f64) -> Option<(Vec<T>, Vec<Vec3<T>>)> {
        if nodes.len() < 4 || nodes.len() > self.point_nodes.capacity() {
            return None;
        }
        let pos: Vec<Vec3<T>> = nodes.iter().map(|&n| self.node_rest[n as usize]).collect();
        let mut phi = vec![T::ZERO; nodes.len()];
        let mut grad = vec![[T::ZERO; 3]; nodes.len()];
        shape_functions(
            self.point_pos[p],
            &pos,
            T::from_f64(support),
            self.settings.weight,
            self.settings.max_condition,
            &mut phi,
            &mut grad,
        )
        .ok()
        .map(|_| (phi, grad))
    }

    /// The support a row needs: the base support, or 1.1 x its farthest node.
    pub(super) fn row_support(&self, p: usize, nodes: &[u32]) -> f64 {
        let x = cast3::<T, f64>(self.point_pos[p]);
        let far = nodes
            .iter()
            .map(|&n| {
                let xn = cast3::<T, f64>(self.node_rest[n as usize]);
                ((xn[0] - x[0]).powi(2) + (xn[1] - x[1]).powi(2) + (xn[2] - x[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max);
        self.support.max(1.1 * far)
    }

    /// The nodes point `p` should keep after a cut: `kept` if it is well posed; otherwise `kept`
    /// plus the nearest visible nodes, one at a time, until it is (within the row capacity and
    /// the nodes' adjacency capacity). Returns `(nodes or None, support, refilled)`.
    pub(super) fn well_posed_row(
        &self,
        p: usize,
        mut kept: Vec<u32>,
        settings: &CutSettings,
    ) -> (Option<Vec<u32>>, f64, bool) {
        let s = self.row_support(p, &kept);
        if self.try_mls(p, &kept, s).is_some() {
            return (Some(kept), s, false);
        }
        let x = cast3::<T, f64>(self.point_pos[p]);
        let xv = DVec3::from(x);
        let radius = settings.refill_radius * self.support;
        let mut candidates: Vec<(f64, u32)> = self
            .nodes_within(x, radius)
            .into_iter()
            .filter(|n| !kept.contains(n) && !self.node_dropped[*n as usize])
            .filter(|&n| self.node_slots.len(n as usize) < self.node_slots.capacity())
            .map(|n| {
                let xn = cast3::<T, f64>(self.node_rest[n as usize]);
                (((xn[0] - x[0]).powi(2) + (xn[1] - x[1]).powi(2) + (xn[2] - x[2]).powi(2)).sqrt(), n)
            })
            .collect();
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (_, n) in candidates {
            if kept.len() >= self.point_nodes.capacity() {
                break;
            }
            // Visibility is checked lazily, nearest first: most rows are well posed again after
            // one to four nodes.
            if self.cut.blocks(xv, DVec3::from(cast3::<T, f64>(self.node_rest[n as usize])), &self.grid) {
                continue;
            }
            kept.push(n);
            kept.sort_unstable();
            let s = self.row_support(p, &kept);
            if self.try_mls(p, &kept, s).is_some() {
                return (Some(kept), s, true);
            }
        }
        (None, self.support, true)
    }

    /// Replaces point `p`'s row (nodes, values, gradients, inverse adjacency, penalty) in place.
    /// An empty `nodes` deactivates the point (its volume no longer counts).
    pub(super) fn rewrite_row(&mut self, p: usize, nodes: &[u32], support: f64) -> Result<()> {
        let cap = self.point_nodes.capacity();
        // Everything that can fail is checked before anything changes.
        if nodes.len() > cap {
            return Err(EfgError::RowOverflow { row: p, needed: nodes.len(), capacity: cap });
        }
        let (phi, grad) = if nodes.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            self.try_mls(p, nodes, support).ok_or_else(|| EfgError::SingularMoment {
                point: p,
                reason: "a row rewritten by a cut is not well posed".into(),
            })?
        };
        let old: Vec<u32> = self.point_nodes.row(p).to_vec();
        if let Some(&n) =
            nodes.iter().find(|n| !old.contains(n) && self.node_slots.len(**n as usize) >= self.node_slots.capacity())
        {
            return Err(EfgError::RowOverflow {
                row: n as usize,
                needed: self.node_slots.capacity() + 1,
                capacity: self.node_slots.capacity(),
            });
        }
        // Remove the old row's entries from its nodes' adjacency.
        for (slot, &n) in old.iter().enumerate() {
            let flat = (p * cap + slot) as u32;
            if let Some(pos) = self.node_slots.row(n as usize).iter().position(|&s| s == flat) {
                self.node_slots.swap_remove(n as usize, pos);
            }
        }
        self.point_nodes.set_row(p, nodes)?;
        self.phi.set_row(p, &phi)?;
        self.grad.set_row(p, &grad)?;
        for (slot, &n) in nodes.iter().enumerate() {
            self.node_slots.push(n as usize, (p * cap + slot) as u32)?;
        }
        self.point_support[p] = T::from_f64(support);
        self.max_point_support = self.max_point_support.max(support);
        if nodes.is_empty() {
            self.point_volume[p] = T::ZERO;
        }
        self.point_stab[p] = T::from_f64(crate::model::build_stabilisation(self, p));
        self.point_symmetric[p] = crate::model::build_symmetric(self, p);
        Ok(())
    }
}
