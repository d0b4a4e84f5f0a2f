//! One simulated body behind one interface, whatever runs it: the CPU in f32 or f64
//! ([`CpuSim`]), or the GPU ([`GpuSim`]). A body owns its model, its render surface's mapping and
//! its stepper; dust, holds, byte counts and the per-node vectors exist once here. The plugin's
//! systems see only [`Simulation`] (boxed in each body's state); nothing here needs Bevy, so the
//! backends can be compared frame by frame without an App (`tests/sim.rs`).

use std::sync::Arc;

use crate::cut::{Blade, CutReport, CutSettings, Pose, RestEdge};
use crate::error::Result;
use crate::gpu::{GpuContext, GpuSolver, GpuSurface};
use crate::math::{Real, Vec3, cast3};
use crate::model::{EfgModel, UploadBytes};
use crate::solver::{EfgBody, SolverSettings};
use crate::surface::SurfaceMapping;

/// Per-node vectors in f64.
pub type Nodal64 = Vec<[f64; 3]>;

/// Per-vertex (or per-node) vectors in f32.
pub type Nodal32 = Vec<[f32; 3]>;

/// Which engine runs a body.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BackendKind {
    /// The CPU, single precision.
    CpuF32,
    /// The CPU, double precision.
    CpuF64,
    /// The GPU (wgpu compute), single precision.
    Gpu,
}

/// What one step did, whatever ran it.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// PCG iterations.
    pub iterations: usize,
    /// Relative residual reached.
    pub relative_residual: f64,
    /// Wall time of the step (ms), the GPU readback included.
    pub ms: f64,
    /// Bytes uploaded to the GPU for the step (dirty row batches after a cut, constraints, and
    /// the contact corrections and holds since the last step; 0 on the CPU).
    pub uploaded_bytes: u64,
    /// Bytes read back from the GPU for the step (its one readback of displacements, velocities
    /// and the solve's scalars, and any state read since the last step; 0 on the CPU).
    pub downloaded_bytes: u64,
}

/// A body being simulated: model, solver and render-surface mapping.
pub trait Simulation: Send {
    /// Which engine runs the body.
    fn kind(&self) -> BackendKind;
    /// Nodes of the model (dust included).
    fn node_count(&self) -> usize;
    /// The body's mass (kg).
    fn total_mass(&self) -> f64;
    /// One implicit step of `dt` under `gravity` (uploads what changed first, on the GPU).
    fn step(&mut self, dt: f64, gravity: [f64; 3]) -> Result<StepInfo>;
    /// Cuts the body where it is now (world poses, deformed shape) and re-maps the surface
    /// vertices the cut touched.
    fn cut(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        edge: &mut RestEdge,
    ) -> Result<CutReport>;
    /// Bytes a batched and a full upload of the changed rows (model and surface) move.
    fn upload_bytes(&self) -> UploadBytes;
    /// Surface vertex positions (surface numbering), world frame.
    fn vertex_positions(&self, out: &mut Vec<[f32; 3]>) -> Result<()>;
    /// Unit vertex normals of the surface at positions `x` (surface numbering).
    fn vertex_normals(&self, x: &[[f32; 3]]) -> Result<Vec<[f32; 3]>>;
    /// The surface vertex's nodes and weights.
    fn vertex_row(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>);
    /// Surface vertices (the split surface's, after cuts).
    fn vertex_count(&self) -> usize;
    /// The render surface at rest (split and capped after cuts).
    fn rest_mesh(&self) -> &crate::model::TriMesh;
    /// The uncut surface's vertex whose attributes vertex `v` copies.
    fn vertex_origin(&self, v: usize) -> u32;
    /// The triangles of [`Simulation::rest_mesh`] that cap cut faces.
    fn cap_triangles(&self) -> std::ops::Range<usize>;
    /// Where each render vertex of the numbering at the last call is now, if cuts renumbered
    /// the surface since ([`crate::surface::SurfaceMapping::take_renumbering`]; the first call
    /// starts the record and answers `None`).
    fn take_vertex_renumbering(&mut self) -> Option<Vec<u32>>;
    /// Node positions (current) and velocities, f64.
    fn node_state(&mut self) -> Result<(Nodal64, Nodal64)>;
    /// Adds `du` to the displacements and `dv` to the velocities (contact projection).
    fn correct(&mut self, du: &[[f64; 3]], dv: &[[f64; 3]]) -> Result<()>;
    /// Lumped nodal masses (kg).
    fn masses(&self) -> Vec<f64>;
    /// Whether node `i` is fixed or held.
    fn is_fixed(&self, i: usize) -> bool;
    /// Holds node `i` at displacement `disp` (a grasp); `None` releases it.
    fn hold(&mut self, i: usize, disp: Option<[f64; 3]>) -> Result<()>;
    /// Node `i`'s rest position.
    fn rest_node(&self, i: usize) -> [f64; 3];
    /// Node `i`'s displacement (on the GPU: as the last step read it back).
    fn displacement(&self, i: usize) -> [f64; 3];
    /// Nodes whose rest position lies within `r` of `x`.
    fn nodes_within(&self, x: [f64; 3], r: f64) -> Vec<u32>;
    /// The connected piece node `i` is in (a label; see [`EfgModel::fragment_label`]).
    fn node_piece(&self, i: usize) -> Option<u32>;
    /// New solver settings (the GPU solver is rebuilt, carrying its state).
    fn set_solver(&mut self, s: SolverSettings) -> Result<()>;
    /// The force the tissue puts on held nodes (a grasp), N: their weight minus the elastic force
    /// the rest of the body pulls them with, at the current state (quasi-static: inertia left
    /// out). `None` where the backend cannot tell.
    fn held_force(&mut self, nodes: &[u32], gravity: [f64; 3]) -> Option<[f64; 3]> {
        let f = self.held_forces(nodes, gravity)?;
        let mut out = [0.0; 3];
        for f in f {
            for a in 0..3 {
                out[a] += f[a];
            }
        }
        Some(out)
    }
    /// [`Simulation::held_force`] per node.
    fn held_forces(&mut self, nodes: &[u32], gravity: [f64; 3]) -> Option<Vec<[f64; 3]>>;
    /// Sets the external nodal forces (N, world frame, one per node) that every following step
    /// applies until they are set again (zeros remove them). Non-finite forces or a wrong count
    /// are refused and leave the forces as they were. On the GPU only the nodes whose force
    /// changed since the last call are uploaded (the whole field where more than a quarter did).
    fn set_external_forces(&mut self, f: &[[f64; 3]]) -> Result<()>;
    /// Makes the body `factor` times as stiff (a live Young's modulus).
    fn scale_stiffness(&mut self, factor: f64) -> Result<()>;
    /// Node positions now (rest + displacement), f32, without a GPU readback (the GPU body's
    /// displacements as its last step read them back).
    fn node_positions(&self, out: &mut Vec<[f32; 3]>);
    /// Integration points at rest.
    fn point_positions(&self) -> Vec<[f32; 3]>;
    /// The cut surface's triangles, rest frame.
    fn cut_triangles(&self) -> Vec<[[f32; 3]; 3]>;
    /// Which preconditioner the steps run, in words.
    fn preconditioner(&self) -> String {
        "Jacobi".into()
    }
    /// From now on maps the render surface on the device in every step (positions, and the
    /// skin's and cut faces' normals), into [`Simulation::device_surface`]'s buffers: `Ok(true)`
    /// on a GPU body, `Ok(false)` where the backend has no device (the CPU maps it on request,
    /// as always).
    fn map_surface_on_device(&mut self) -> Result<bool> {
        Ok(false)
    }
    /// The device buffers the render surface is mapped into every step, once
    /// [`Simulation::map_surface_on_device`] turned it on; `None` between a cut and the step
    /// that syncs the device with it (the surface is then mapped on the CPU, as without), and
    /// for good should the device surface have been given up (a sync that failed).
    fn device_surface(&self) -> Option<DeviceSurface> {
        None
    }
}

/// A GPU body's render surface as the device holds it after each step (see
/// [`Simulation::map_surface_on_device`]): 3 f32 a vertex in the numbering of
/// [`Simulation::rest_mesh`], for a renderer to read in place. The buffers are made again when
/// a long cutting session outgrows them, so take them again after each step that followed a
/// cut.
#[derive(Debug, Clone)]
pub struct DeviceSurface {
    /// Deformed vertex positions (world frame).
    pub positions: wgpu::Buffer,
    /// Unit normals from the skin's triangles.
    pub normals: wgpu::Buffer,
    /// Unit normals from the cut faces' triangles (`(0, 1, 0)` for a vertex on none).
    pub cap_normals: wgpu::Buffer,
    /// Vertices the buffers hold now.
    pub vertices: u32,
}

/// No label: a surface vertex all of whose nodes are dust, or a triangle of such vertices only.
pub const NO_LABEL: u32 = u32::MAX;

/// Per surface vertex of `sim`, the label of its heaviest node that has one (`label(node)`, a
/// piece label typically; [`NO_LABEL`] where none has).
pub fn vertex_labels(sim: &dyn Simulation, label: impl Fn(u32) -> Option<u32>) -> Vec<u32> {
    let (mut nodes, mut weights) = (Vec::new(), Vec::new());
    (0..sim.vertex_count())
        .map(|v| {
            sim.vertex_row(v, &mut nodes, &mut weights);
            let mut best = (NO_LABEL, f64::NEG_INFINITY);
            for (&n, &w) in nodes.iter().zip(&weights) {
                if let Some(p) = label(n)
                    && w > best.1
                {
                    best = (p, w);
                }
            }
            best.0
        })
        .collect()
}

/// The piece each triangle of a surface goes to, given each vertex's piece (`vertex_piece`,
/// [`NO_LABEL`] for none): a whole connected component of the triangles goes to one piece, the
/// one most of its labelled vertices name (ties to the lower label), so that each piece's
/// triangles are closed where the surface is, but for the triangles across two pieces it
/// leaves out (holes where the cut left the surface joined). [`NO_LABEL`] for a component with no labelled
/// vertex, for a triangle naming a vertex past `vertex_piece`, and for a triangle whose corners
/// name two pieces ([`straddles`]); neither joins anything.
pub fn triangle_pieces(triangles: &[[u32; 3]], vertex_piece: &[u32]) -> Vec<u32> {
    let n = vertex_piece.len();
    let valid: Vec<bool> =
        triangles.iter().map(|t| t.iter().all(|&v| (v as usize) < n) && !straddles(t, vertex_piece)).collect();
    let mut sets = crate::math::UnionFind::new(n);
    for (t, _) in triangles.iter().zip(&valid).filter(|&(_, &ok)| ok) {
        sets.union(t[0], t[1]);
        sets.union(t[0], t[2]);
    }
    let mut votes: std::collections::HashMap<(u32, u32), usize> = std::collections::HashMap::new();
    for (v, &p) in vertex_piece.iter().enumerate() {
        if p != NO_LABEL {
            *votes.entry((sets.find(v as u32), p)).or_insert(0) += 1;
        }
    }
    let mut component_piece: std::collections::HashMap<u32, (usize, u32)> = std::collections::HashMap::new();
    for ((c, p), n) in votes {
        let e = component_piece.entry(c).or_insert((0, p));
        if n > e.0 || (n == e.0 && p < e.1) {
            *e = (n, p);
        }
    }
    triangles
        .iter()
        .zip(&valid)
        .map(|(t, &ok)| {
            if !ok {
                return NO_LABEL;
            }
            component_piece.get(&sets.find(t[0])).map_or(NO_LABEL, |&(_, p)| p)
        })
        .collect()
}

/// Whether triangle `t`'s corners name two different pieces (`vertex_piece`, corners with
/// [`NO_LABEL`] or past it not counted). Such a triangle is the surface of neither piece: where a
/// cut severed the body but left its render surface joined there, it stretches across the gap
/// as the pieces part (a pale strand in `tumor_resection` driven by hand). The plugin leaves it
/// out of the pieces' meshes. Contact between soft bodies leaves out these and also a triangle
/// with a corner in no piece (dust), so its count (`contact::Skipped::straddling_triangles`)
/// can be the larger.
pub fn straddles(t: &[u32; 3], vertex_piece: &[u32]) -> bool {
    let mut first = NO_LABEL;
    for &v in t {
        match vertex_piece.get(v as usize).copied() {
            None | Some(NO_LABEL) => {}
            Some(p) if first == NO_LABEL => first = p,
            Some(p) if p != first => return true,
            Some(_) => {}
        }
    }
    false
}

/// A nodal force field for [`Simulation::set_external_forces`]: one finite value per node.
fn check_external(f: &[[f64; 3]], nodes: usize) -> Result<()> {
    if f.len() != nodes {
        return Err(crate::EfgError::InvalidSetting(format!("expected {nodes} nodal forces, got {}", f.len())));
    }
    if !f.iter().flatten().all(|c| c.is_finite()) {
        return Err(crate::EfgError::NonFiniteInput("external nodal forces".into()));
    }
    Ok(())
}

fn cut_triangles_of<T: Real>(m: &EfgModel<T>) -> Vec<[[f32; 3]; 3]> {
    m.cut_surface().triangles().iter().map(|t| t.map(|p| p.as_vec3().to_array())).collect()
}

/// A CPU body in `T` precision.
pub struct CpuSim<T: Real> {
    /// The body (model, state, solver).
    pub body: EfgBody<T>,
    /// Its render surface's mapping.
    pub surface: SurfaceMapping<T>,
    gravity: Option<[f64; 3]>,
}

impl<T: Real> CpuSim<T> {
    /// A CPU body with its surface mapping.
    pub fn new(body: EfgBody<T>, surface: SurfaceMapping<T>) -> Self {
        Self { body, surface, gravity: None }
    }
}

impl<T: Real> Simulation for CpuSim<T> {
    fn kind(&self) -> BackendKind {
        if T::NAME == "f64" { BackendKind::CpuF64 } else { BackendKind::CpuF32 }
    }
    fn node_count(&self) -> usize {
        self.body.model().node_count()
    }
    fn total_mass(&self) -> f64 {
        self.body.model().total_mass()
    }
    fn step(&mut self, dt: f64, gravity: [f64; 3]) -> Result<StepInfo> {
        if self.gravity != Some(gravity) {
            self.body.set_gravity(gravity)?;
            self.gravity = Some(gravity);
        }
        let s = self.body.step(dt)?;
        self.body.model_mut().clear_dirty();
        self.surface.clear_dirty();
        Ok(StepInfo {
            iterations: s.iterations,
            relative_residual: s.relative_residual,
            ms: s.total_ms,
            uploaded_bytes: 0,
            downloaded_bytes: 0,
        })
    }
    fn cut(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        edge: &mut RestEdge,
    ) -> Result<CutReport> {
        // the render surface's split beside the multigrid levels' update
        let surface = &mut self.surface;
        let (r, split) = self
            .body
            .cut_deformed_and(blade, from, to, settings, edge, |model, r| surface.update_after_cut(model, r))?;
        split?;
        Ok(r)
    }
    fn upload_bytes(&self) -> UploadBytes {
        let (a, b) = (self.body.model().upload_bytes(), self.surface.upload_bytes());
        UploadBytes { batched: a.batched + b.batched, full: a.full + b.full }
    }
    fn vertex_positions(&self, out: &mut Vec<[f32; 3]>) -> Result<()> {
        let mut x = Vec::new();
        self.surface.positions_into(self.body.displacements(), &mut x)?;
        out.clear();
        out.extend(x.iter().map(|p| cast3::<T, f32>(*p)));
        Ok(())
    }
    fn vertex_normals(&self, x: &[[f32; 3]]) -> Result<Vec<[f32; 3]>> {
        let xt: Vec<Vec3<T>> = x.iter().map(|p| cast3::<f32, T>(*p)).collect();
        Ok(self.surface.normals(&xt)?.into_iter().map(cast3::<T, f32>).collect())
    }
    fn vertex_row(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>) {
        self.surface.vertex_row_into(v, nodes, weights);
    }
    fn vertex_count(&self) -> usize {
        self.surface.mesh().positions.len()
    }
    fn rest_mesh(&self) -> &crate::model::TriMesh {
        self.surface.mesh()
    }
    fn vertex_origin(&self, v: usize) -> u32 {
        self.surface.vertex_origin(v)
    }
    fn cap_triangles(&self) -> std::ops::Range<usize> {
        self.surface.cap_triangles()
    }
    fn take_vertex_renumbering(&mut self) -> Option<Vec<u32>> {
        self.surface.track_renumbering();
        self.surface.take_renumbering()
    }
    fn node_state(&mut self) -> Result<(Nodal64, Nodal64)> {
        let x = self.body.positions().into_iter().map(cast3::<T, f64>).collect();
        let v = self.body.velocities().iter().map(|v| cast3::<T, f64>(*v)).collect();
        Ok((x, v))
    }
    fn correct(&mut self, du: &[[f64; 3]], dv: &[[f64; 3]]) -> Result<()> {
        let u: Vec<Vec3<T>> = self
            .body
            .displacements()
            .iter()
            .zip(du)
            .map(|(u, d)| std::array::from_fn(|a| u[a] + T::from_f64(d[a])))
            .collect();
        let v: Vec<Vec3<T>> = self
            .body
            .velocities()
            .iter()
            .zip(dv)
            .map(|(v, d)| std::array::from_fn(|a| v[a] + T::from_f64(d[a])))
            .collect();
        self.body.set_displacements(&u)?;
        self.body.set_velocities(&v)
    }
    fn masses(&self) -> Vec<f64> {
        self.body.model().masses().iter().map(|m| m.to_f64()).collect()
    }
    fn is_fixed(&self, i: usize) -> bool {
        self.body.model().is_fixed(i)
    }
    fn hold(&mut self, i: usize, disp: Option<[f64; 3]>) -> Result<()> {
        match disp {
            Some(d) => self.body.model_mut().prescribe(i, d),
            None => self.body.model_mut().free(i),
        }
    }
    fn rest_node(&self, i: usize) -> [f64; 3] {
        cast3(self.body.model().node_positions()[i])
    }
    fn displacement(&self, i: usize) -> [f64; 3] {
        cast3(self.body.displacements()[i])
    }
    fn nodes_within(&self, x: [f64; 3], r: f64) -> Vec<u32> {
        self.body.model().nodes_within(x, r)
    }
    fn node_piece(&self, i: usize) -> Option<u32> {
        self.body.model().fragment_label(i)
    }
    fn set_solver(&mut self, s: SolverSettings) -> Result<()> {
        self.body.set_settings(s)
    }
    fn scale_stiffness(&mut self, factor: f64) -> Result<()> {
        self.body.scale_stiffness(factor)
    }
    fn held_forces(&mut self, nodes: &[u32], gravity: [f64; 3]) -> Option<Vec<[f64; 3]>> {
        let f = self.body.elastic_forces();
        let m = self.body.model().masses();
        nodes
            .iter()
            .map(|&n| {
                let (fi, mi) = (f.get(n as usize)?, m.get(n as usize)?.to_f64());
                Some(std::array::from_fn(|a| mi * gravity[a] + fi[a].to_f64()))
            })
            .collect()
    }
    fn set_external_forces(&mut self, f: &[[f64; 3]]) -> Result<()> {
        check_external(f, self.body.model().node_count())?;
        for (e, f) in self.body.external_forces_mut().iter_mut().zip(f) {
            *e = cast3(*f);
        }
        Ok(())
    }
    fn node_positions(&self, out: &mut Vec<[f32; 3]>) {
        out.clear();
        let m = self.body.model();
        out.extend(
            m.node_positions()
                .iter()
                .zip(self.body.displacements())
                .map(|(x, u)| std::array::from_fn(|a| (x[a] + u[a]).to_f64() as f32)),
        );
    }
    fn point_positions(&self) -> Vec<[f32; 3]> {
        self.body.model().point_positions().iter().map(|p| cast3::<T, f32>(*p)).collect()
    }
    fn cut_triangles(&self) -> Vec<[[f32; 3]; 3]> {
        cut_triangles_of(self.body.model())
    }
    fn preconditioner(&self) -> String {
        let what = match self.body.multigrid_levels() {
            Some(levels) => format!("multigrid, coarse levels {levels:?} nodes"),
            None => "Jacobi".into(),
        };
        match self.body.preconditioner_note() {
            Some(note) => format!("{what} (automatic: {note})"),
            None => what,
        }
    }
}

/// A GPU body: the model stays on the CPU (cuts rewrite its rows), the state on the device.
pub struct GpuSim {
    ctx: Arc<GpuContext>,
    model: EfgModel<f32>,
    solver: GpuSolver,
    surface: SurfaceMapping<f32>,
    u: Vec<Vec3<f32>>,
    dust: Vec<u32>,
    /// Nodes whose hold changed since the last step (their constraints go up before it).
    constraint_nodes: Vec<u32>,
    /// u and v as the device holds them: the step's own readback, with the contact's corrections
    /// applied (so contact needs no second readback and corrections go up node by node).
    state_cache: Option<(crate::gpu::NodalField, crate::gpu::NodalField)>,
    /// Bytes uploaded since the last step (corrections, holds), reported with the next step.
    pending_up: u64,
    /// Bytes read back since the last step (a state read outside the step).
    pending_down: u64,
    /// Why the GPU's multigrid V-cycle was turned off after a cut, if it was (said in
    /// [`Simulation::preconditioner`], so the panel shows it rather than Jacobi silently).
    multigrid_lost: Option<String>,
    /// The external nodal forces set last, if any (a rebuilt solver gets them again).
    external: Option<Vec<Vec3<f32>>>,
    /// The render surface on the device, mapped in each step's submission from the solver's
    /// displacements ([`Simulation::map_surface_on_device`]).
    device_surface: Option<GpuSurface>,
    /// A cut changed the split surface since the device surface was synced.
    device_surface_stale: bool,
    /// Why the device surface was given up, if it was (the CPU maps the surface again).
    device_surface_lost: Option<String>,
}

impl GpuSim {
    /// A GPU body for `model` (uploaded whole) with its surface mapping, on `ctx`.
    pub fn with_surface(
        ctx: Arc<GpuContext>,
        model: &mut EfgModel<f32>,
        settings: SolverSettings,
        surface: SurfaceMapping<f32>,
    ) -> Result<Self> {
        let solver = GpuSolver::new(&ctx, model, settings)?;
        let u = vec![[0.0; 3]; model.node_count()];
        Ok(Self {
            ctx,
            model: model.clone(),
            solver,
            surface,
            u,
            dust: Vec::new(),
            constraint_nodes: Vec::new(),
            state_cache: None,
            pending_up: 0,
            pending_down: 0,
            multigrid_lost: None,
            external: None,
            device_surface: None,
            device_surface_stale: false,
            device_surface_lost: None,
        })
    }

    /// What the device surface holds now (positions, the skin's normals, the cut faces'
    /// normals), read back: a check of [`Simulation::map_surface_on_device`] (a renderer reads
    /// the buffers in place). `None` while the surface is not mapped on the device.
    pub fn read_device_surface(&self) -> Result<Option<(Nodal32, Nodal32, Nodal32)>> {
        self.device_surface.as_ref().map(|ds| ds.read_current(&self.ctx)).transpose()
    }

    /// Maps the device surface again from the displacements the device holds now (after a
    /// correction or a failed step), in a submission of its own.
    fn remap_device_surface(&mut self) -> Result<()> {
        if let Some(ds) = &self.device_surface {
            let mut enc = self.ctx.device.create_command_encoder(&Default::default());
            ds.encode(&mut enc)?;
            self.ctx.queue.submit([enc.finish()]);
        }
        Ok(())
    }

    /// u and v as the device holds them: the cache, or (after a rebuild) a blocking readback.
    fn state(&mut self) -> Result<(crate::gpu::NodalField, crate::gpu::NodalField)> {
        match self.state_cache.take() {
            Some(state) => Ok(state),
            None => {
                self.pending_down += 2 * self.model.node_count() as u64 * 12;
                self.solver.read_state(&self.ctx)
            }
        }
    }
}

impl Simulation for GpuSim {
    fn kind(&self) -> BackendKind {
        BackendKind::Gpu
    }
    fn node_count(&self) -> usize {
        self.model.node_count()
    }
    fn total_mass(&self) -> f64 {
        self.model.total_mass()
    }
    fn step(&mut self, dt: f64, gravity: [f64; 3]) -> Result<StepInfo> {
        let mut up = self.solver.upload(&self.ctx, &mut self.model) + std::mem::take(&mut self.pending_up);
        if let Some(e) = self.solver.take_multigrid_error() {
            self.multigrid_lost = Some(e.to_string());
        }
        self.state_cache = None;
        let n = self.model.node_count() as u64;
        if !self.constraint_nodes.is_empty() {
            let mut nodes = std::mem::take(&mut self.constraint_nodes);
            nodes.sort_unstable();
            nodes.dedup();
            if nodes.len() as u64 > n / 4 {
                self.solver.sync_constraints(&self.ctx, &self.model);
                up += 2 * n * 12; // fixed flags and prescribed displacements
            } else {
                up += self.solver.sync_constraint_nodes(&self.ctx, &self.model, &nodes)?;
            }
        }
        if !self.dust.is_empty() {
            self.solver.hold_nodes(&self.ctx, &self.dust, &self.u)?;
            up += self.dust.len() as u64 * 36;
            self.dust.clear();
        }
        if let Some(ds) = self.device_surface.as_mut()
            && self.device_surface_stale
        {
            // what the cuts since the last step changed in the split surface
            match ds.sync(&self.ctx, &mut self.surface) {
                Ok(bytes) => up += bytes,
                Err(e) => {
                    // the surface is mapped on the CPU again (the renderer is told by
                    // `device_surface` turning `None`)
                    self.device_surface = None;
                    self.device_surface_lost = Some(e.to_string());
                }
            }
            self.device_surface_stale = false;
        }
        let t = std::time::Instant::now();
        let map = self.device_surface.as_ref().map(|ds| move |enc: &mut wgpu::CommandEncoder| ds.encode(enc));
        let then: Option<&crate::gpu::EncodeAfter<'_>> = map.as_ref().map(|m| m as _);
        let s = match self.solver.step_then(&self.ctx, &self.model, dt, gravity, &mut self.u, then) {
            Ok(s) => s,
            Err(e) => {
                // the solver restored its state; the surface maps it again (the step's error is
                // the one reported)
                if let Err(lost) = self.remap_device_surface() {
                    self.device_surface = None;
                    self.device_surface_lost = Some(lost.to_string());
                }
                return Err(e);
            }
        };
        // the step read back u and v together: the contact this frame works from them
        self.state_cache = Some((self.u.clone(), self.solver.velocities().to_vec()));
        self.surface.clear_dirty();
        Ok(StepInfo {
            iterations: s.iterations,
            relative_residual: s.relative_residual,
            ms: t.elapsed().as_secs_f64() * 1e3,
            uploaded_bytes: up,
            downloaded_bytes: self.solver.readback_bytes() * s.attempts as u64 + std::mem::take(&mut self.pending_down),
        })
    }
    fn cut(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        edge: &mut RestEdge,
    ) -> Result<CutReport> {
        let r = self.model.cut_deformed(blade, from, to, settings, &self.u, edge)?;
        // the device surface is out of date from here until the next step syncs it
        self.device_surface_stale = true;
        self.surface.update_after_cut(&self.model, &r)?;
        for &n in &r.dropped_nodes {
            // held still on the device before the next step, as the CPU body does at once
            self.model.fixed[n as usize] = true;
            self.model.prescribed[n as usize] = self.u[n as usize];
        }
        self.dust.extend_from_slice(&r.dropped_nodes);
        Ok(r)
    }
    fn upload_bytes(&self) -> UploadBytes {
        let (a, b) = (self.model.upload_bytes(), self.surface.upload_bytes());
        UploadBytes { batched: a.batched + b.batched, full: a.full + b.full }
    }
    fn vertex_positions(&self, out: &mut Vec<[f32; 3]>) -> Result<()> {
        self.surface.positions_into(&self.u, out)
    }
    fn vertex_normals(&self, x: &[[f32; 3]]) -> Result<Vec<[f32; 3]>> {
        self.surface.normals(x)
    }
    fn vertex_row(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>) {
        self.surface.vertex_row_into(v, nodes, weights);
    }
    fn vertex_count(&self) -> usize {
        self.surface.mesh().positions.len()
    }
    fn rest_mesh(&self) -> &crate::model::TriMesh {
        self.surface.mesh()
    }
    fn vertex_origin(&self, v: usize) -> u32 {
        self.surface.vertex_origin(v)
    }
    fn cap_triangles(&self) -> std::ops::Range<usize> {
        self.surface.cap_triangles()
    }
    fn take_vertex_renumbering(&mut self) -> Option<Vec<u32>> {
        self.surface.track_renumbering();
        self.surface.take_renumbering()
    }
    fn node_state(&mut self) -> Result<(Nodal64, Nodal64)> {
        // the step's own readback: the soft contact and the rapier contact share it
        let (u, v) = self.state()?;
        self.u = u.clone();
        let x = self
            .model
            .node_positions()
            .iter()
            .zip(&self.u)
            .map(|(x, u)| std::array::from_fn(|a| (x[a] + u[a]) as f64))
            .collect();
        let v64 = v.iter().map(|v| cast3::<f32, f64>(*v)).collect();
        self.state_cache = Some((u, v));
        Ok((x, v64))
    }
    fn correct(&mut self, du: &[[f64; 3]], dv: &[[f64; 3]]) -> Result<()> {
        let n = self.model.node_count();
        if du.len() != n || dv.len() != n {
            return Err(crate::error::EfgError::InvalidSetting(format!("correct: expected {n} nodal values")));
        }
        let (mut u, mut v) = self.state()?;
        // only the nodes the correction moves go up (in runs of consecutive nodes)
        let moved: Vec<u32> = (0..n).filter(|&i| du[i] != [0.0; 3] || dv[i] != [0.0; 3]).map(|i| i as u32).collect();
        for &i in &moved {
            let i = i as usize;
            for a in 0..3 {
                u[i][a] += du[i][a] as f32;
                v[i][a] += dv[i][a] as f32;
            }
        }
        match self.solver.set_nodes(&self.ctx, &moved, &u, &v) {
            Ok(bytes) => self.pending_up += bytes,
            Err(e) => {
                self.state_cache = None;
                return Err(e);
            }
        }
        for &i in &moved {
            self.u[i as usize] = u[i as usize];
        }
        self.state_cache = Some((u, v));
        if !moved.is_empty() {
            // the surface on the device follows the correction (a submission, no readback)
            self.remap_device_surface()?;
        }
        Ok(())
    }
    fn masses(&self) -> Vec<f64> {
        self.model.masses().iter().map(|&m| m as f64).collect()
    }
    fn is_fixed(&self, i: usize) -> bool {
        self.model.is_fixed(i)
    }
    fn hold(&mut self, i: usize, disp: Option<[f64; 3]>) -> Result<()> {
        match disp {
            Some(d) => self.model.prescribe(i, d)?,
            None => self.model.free(i)?,
        }
        self.constraint_nodes.push(i as u32);
        Ok(())
    }
    fn rest_node(&self, i: usize) -> [f64; 3] {
        cast3(self.model.node_positions()[i])
    }
    fn displacement(&self, i: usize) -> [f64; 3] {
        cast3(self.u[i])
    }
    fn nodes_within(&self, x: [f64; 3], r: f64) -> Vec<u32> {
        self.model.nodes_within(x, r)
    }
    fn node_piece(&self, i: usize) -> Option<u32> {
        self.model.fragment_label(i)
    }
    fn set_solver(&mut self, s: SolverSettings) -> Result<()> {
        // The solver's settings are baked into its passes: build a new one and carry the state.
        let (u, v) = self.state()?;
        let mut solver = GpuSolver::new(&self.ctx, &mut self.model, s)?;
        solver.set_state(&self.ctx, &u, &v)?;
        solver.hold_nodes(&self.ctx, &self.dust, &u)?;
        if let Some(f) = &self.external {
            solver.set_external(&self.ctx, f)?;
            self.pending_up += f.len() as u64 * 12;
        }
        self.pending_up += 2 * u.len() as u64 * 12 + self.dust.len() as u64 * 36;
        self.dust.clear();
        self.solver = solver;
        if let Some(ds) = self.device_surface.as_mut() {
            ds.bind_displacements(&self.ctx, self.solver.state_buffer())?;
        }
        self.remap_device_surface()?;
        self.multigrid_lost = None; // a fresh solver builds its levels again
        self.state_cache = Some((u, v));
        Ok(())
    }
    fn held_forces(&mut self, nodes: &[u32], gravity: [f64; 3]) -> Option<Vec<[f64; 3]>> {
        // On the CPU from the model and the displacements the step read back: the force each
        // point adjacent to a held node puts on it, plus the node's weight. Only the points
        // touching held nodes are evaluated. A corotational body's points are corotated with
        // their rotation from u (the device keeps its own): the linear force of a piece that
        // turned is the turn's spurious strain, and in `tumor_resection` it pressed the tilted
        // piece's bottom into the table, so its holds there never let go in the lift.
        let corotated = self.solver.settings().elastic_model == crate::solver::ElasticModel::Corotational;
        let model = &self.model;
        let n = model.node_count();
        if self.u.len() != n || nodes.iter().any(|&k| k as usize >= n) {
            return None;
        }
        let cap = model.point_nodes().capacity();
        let mut out = vec![[0.0f32; 3]; cap];
        let mut cache: std::collections::HashMap<u32, Vec<Vec3<f32>>> = std::collections::HashMap::new();
        let masses = model.masses();
        let mut forces = Vec::with_capacity(nodes.len());
        for &k in nodes {
            let mut f = [0.0f64; 3];
            for &slot in model.node_slots().row(k as usize) {
                let (p, s) = (slot as usize / cap, slot as usize % cap);
                let pf = cache.entry(p as u32).or_insert_with(|| {
                    if corotated {
                        crate::solver::kernels::point_forces_corotated_one(model, p, &self.u, &mut out);
                    } else {
                        crate::solver::kernels::point_forces_one(model, p, &self.u, &mut out);
                    }
                    out.clone()
                });
                for a in 0..3 {
                    f[a] += pf[s][a] as f64;
                }
            }
            let m = masses[k as usize] as f64;
            forces.push(std::array::from_fn(|a| m * gravity[a] + f[a]));
        }
        Some(forces)
    }
    fn set_external_forces(&mut self, f: &[[f64; 3]]) -> Result<()> {
        let n = self.model.node_count();
        check_external(f, n)?;
        let f: Vec<Vec3<f32>> = f.iter().map(|f| cast3(*f)).collect();
        // only the nodes whose force changed (bit for bit) go up (none set: the device holds
        // zeros), the whole field where more than a quarter changed
        let old = |i: usize| self.external.as_ref().map_or([0; 3], |o| o[i].map(f32::to_bits));
        let changed: Vec<u32> = (0..n).filter(|&i| old(i) != f[i].map(f32::to_bits)).map(|i| i as u32).collect();
        if changed.len() > n / 4 {
            self.solver.set_external(&self.ctx, &f)?;
            self.pending_up += n as u64 * 12;
        } else {
            self.pending_up += self.solver.set_external_nodes(&self.ctx, &changed, &f)?;
        }
        self.external = f.iter().any(|f| f.map(f32::to_bits) != [0; 3]).then_some(f);
        Ok(())
    }
    fn preconditioner(&self) -> String {
        let what = match self.solver.multigrid_levels() {
            Some(levels) => format!("multigrid (GPU), coarse levels {levels:?}"),
            None => "Jacobi (GPU)".to_string(),
        };
        let mut what = format!("{what}; {} iterations dispatched a step", self.solver.iteration_budget());
        if let Some(e) = &self.multigrid_lost {
            what.push_str(&format!("; multigrid turned off after a cut: {e}"));
        }
        match self.solver.preconditioner_note() {
            Some(note) => format!("{what} (automatic: {note})"),
            None => what,
        }
    }
    fn scale_stiffness(&mut self, factor: f64) -> Result<()> {
        // the stiffness scale lives in the point rows (a batched upload) and the preconditioner
        // in the solver: a new solver picks up both
        self.model.scale_stiffness_where(|_| true, factor)?;
        let s = *self.solver.settings();
        self.set_solver(s)
    }
    fn node_positions(&self, out: &mut Vec<[f32; 3]>) {
        out.clear();
        out.extend(self.model.node_positions().iter().zip(&self.u).map(|(x, u)| std::array::from_fn(|a| x[a] + u[a])));
    }
    fn point_positions(&self) -> Vec<[f32; 3]> {
        self.model.point_positions().to_vec()
    }
    fn cut_triangles(&self) -> Vec<[[f32; 3]; 3]> {
        cut_triangles_of(&self.model)
    }
    fn map_surface_on_device(&mut self) -> Result<bool> {
        if let Some(why) = &self.device_surface_lost {
            return Err(crate::error::EfgError::NoGpu(format!("the device surface was given up: {why}")));
        }
        if self.device_surface.is_none() {
            let mut ds = GpuSurface::new(&self.ctx, &mut self.surface, self.model.node_count())?;
            ds.bind_displacements(&self.ctx, self.solver.state_buffer())?;
            self.pending_up += ds.full_bytes();
            self.device_surface = Some(ds);
            self.device_surface_stale = false;
            // the state as it is now, until the next step maps it again
            self.remap_device_surface()?;
        }
        Ok(true)
    }
    fn device_surface(&self) -> Option<DeviceSurface> {
        if self.device_surface_stale {
            return None; // a cut since the last step: synced by the next
        }
        self.device_surface.as_ref().map(|ds| DeviceSurface {
            positions: ds.positions_buffer().clone(),
            normals: ds.normals_buffer().clone(),
            cap_normals: ds.cap_normals_buffer().clone(),
            vertices: ds.vertex_count() as u32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Invariant: every triangle of a connected component goes to the piece most of the
    /// component's labelled vertices name (ties to the lower label), unlabelled vertices do not
    /// vote, a component with no labelled vertex goes to none, and a triangle whose corners
    /// name two pieces goes to none and joins nothing. Exact (labels, no tolerance).
    #[test]
    fn a_connected_component_goes_whole_to_its_majority_piece() {
        // two tetrahedra's surfaces (vertices 0-3, 8-11) and a strip of four triangles (4-7, 12, 13)
        let tet = |o: u32| [[o, o + 1, o + 2], [o, o + 3, o + 1], [o + 1, o + 3, o + 2], [o, o + 2, o + 3]];
        let mut tris: Vec<[u32; 3]> = [0, 8].into_iter().flat_map(tet).collect();
        tris.extend([[4, 5, 6], [5, 7, 6], [6, 7, 12], [7, 13, 12]]);
        let labels = [
            1, 1, 1, NO_LABEL, // majority 1
            2, NO_LABEL, NO_LABEL, NO_LABEL, // the strip: one vote for 2 ...
            NO_LABEL, NO_LABEL, NO_LABEL, NO_LABEL, // dust
            NO_LABEL, 0, // ... one for 0 at its other end, in no triangle with the 2: the lower, 0
        ];
        tris.push([0, 1, 14]); // names a vertex past the labels: no piece, and joins nothing
        let got = triangle_pieces(&tris, &labels);
        assert_eq!(got[..4], [1; 4]);
        assert_eq!(got[4..8], [NO_LABEL; 4]);
        assert_eq!(got[8..12], [0; 4]);
        assert_eq!(got[12], NO_LABEL);

        // the first tetrahedron's vertex 2 in piece 0: its three triangles straddle (no piece),
        // and without them the 0 is alone, so the remaining triangle goes to 1
        let mut labels = labels;
        labels[2] = 0;
        let got = triangle_pieces(&tris, &labels);
        assert_eq!(got[..4], [NO_LABEL, 1, NO_LABEL, NO_LABEL]);
        assert!(straddles(&[0, 1, 2], &labels) && !straddles(&[0, 3, 1], &labels));
        assert!(!straddles(&[0, 3, 14], &labels), "unlabelled and missing corners name no piece");

        // two patches, two votes for 1 and one for 0, joined only by a straddling triangle:
        // each keeps its own piece (joined, both would go to 1)
        let labels = [1, 1, NO_LABEL, 0, NO_LABEL, NO_LABEL];
        let got = triangle_pieces(&[[0, 1, 2], [3, 4, 5], [2, 1, 3]], &labels);
        assert_eq!(got, [1, 0, NO_LABEL]);
    }
}
