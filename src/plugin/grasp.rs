//! Grasping: the [`Grasper`] component (forceps); the core plugin's `systems::grasp` drives it.

use super::*;

/// Forceps: while `closed`, the body nodes that were within `radius` of the entity when it
/// closed follow it rigidly; opening releases them. With [`EfgSettings::spread_tool_motion`]
/// (the default) they follow their transform a share a step where a slow frame runs several
/// fixed steps.
#[derive(Component, Debug, Clone, Default, Reflect)]
#[reflect(Component)]
#[require(Transform)]
pub struct Grasper {
    /// Grasp radius (m).
    pub radius: f32,
    /// Closed (holding) or open.
    pub closed: bool,
    /// The force the held tissue puts on the forceps in the last step (N, world frame): the
    /// held nodes' weight and the tissue's pull on them, what a haptic device renders. Zero
    /// while open; `None` while holding a body whose backend cannot tell (the GPU backend).
    pub force: Option<Vec3>,
    #[reflect(ignore)]
    pub(super) held: Vec<(Entity, Vec<(u32, Vec3)>)>,
    /// Where the forceps were at the last step (they move there from it: see
    /// `systems::step_share`).
    #[reflect(ignore)]
    pub(super) at: Option<crate::cut::Pose>,
    /// How they follow their transform over a frame's steps.
    #[reflect(ignore)]
    pub(super) follow: super::systems::ToolFollow,
}

impl Grasper {
    /// Open forceps grasping within `radius`.
    pub fn new(radius: f32) -> Self {
        Self { radius, closed: false, force: Some(Vec3::ZERO), held: Vec::new(), at: None, follow: Default::default() }
    }

    /// How many nodes it holds.
    pub fn held_nodes(&self) -> usize {
        self.held.iter().map(|(_, n)| n.len()).sum()
    }
}
