//! Cutting: [`EfgCutPlugin`] and the [`CuttingTool`] component it drives (the system itself is
//! `systems::cut_bodies`).

use super::*;

/// Cutting bodies with [`CuttingTool`]s.
pub struct EfgCutPlugin;

impl Plugin for EfgCutPlugin {
    fn build(&self, app: &mut App) {
        let s = app.world().get_resource::<EfgSchedule>().map(|s| s.0).unwrap_or_else(|| FixedUpdate.intern());
        app.register_type::<CuttingTool>().add_systems(s, systems::cut_bodies.in_set(EfgSystems::Cut));
    }
}

/// A blade: its segments (in the entity's frame) cut every body they sweep through between two
/// steps. Put it on any entity with a transform (a rapier kinematic body, typically). Where a
/// slow frame runs several fixed steps after the transform moved, the blade moves a share a step
/// and cuts every half cell ([`EfgSettings::spread_tool_motion`], the default), or sweeps the
/// whole motion in the first step with it off.
#[derive(Component, Debug, Clone, Reflect)]
#[reflect(Component)]
#[require(Transform)]
pub struct CuttingTool {
    /// The cutting edge, in the entity's frame.
    pub blade: Blade,
    /// Cuts only while enabled.
    pub enabled: bool,
    /// Sweep limits and fragment size.
    pub settings: CutSettings,
    /// Where the blade was at its last cut: the next cut sweeps from there.
    #[reflect(ignore)]
    pub(super) last: Option<Pose>,
    /// Where the blade was at the last step (ahead of `last` while a spread motion waits to
    /// cut, see [`EfgSettings::spread_tool_motion`]).
    #[reflect(ignore)]
    pub(super) at: Option<Pose>,
    /// How it follows its transform over a frame's steps.
    #[reflect(ignore)]
    pub(super) follow: super::systems::ToolFollow,
    /// Per body: the blade's trailing edge in its rest shape, so that the frames of one stroke
    /// join (cleared when the tool is disabled or jumps).
    #[reflect(ignore)]
    pub(super) edges: std::collections::HashMap<Entity, crate::cut::RestEdge>,
}

impl CuttingTool {
    /// An enabled tool with the default cut settings.
    pub fn new(blade: Blade) -> Self {
        Self {
            blade,
            enabled: true,
            settings: CutSettings::default(),
            last: None,
            at: None,
            follow: Default::default(),
            edges: Default::default(),
        }
    }
}
