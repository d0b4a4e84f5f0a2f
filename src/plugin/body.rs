//! What a scene spawns ([`SoftBody`] and what it is made of) and what it reads back per body
//! and frame ([`BodyStats`], [`EfgFrameStats`], [`EfgFragment`]).

use super::*;

/// How finely a body is resolved.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub enum Resolution {
    /// Background cell size (m).
    CellSize(f64),
    /// About this many cells.
    Cells(usize),
    /// The finest resolution whose step fits this many milliseconds, from a step timed on a
    /// coarse probe of the same body on the same backend (the step's cost is linear in cells).
    FrameBudgetMs(f64),
    /// A resolution whose discretisation error is estimated to stay below this relative error
    /// (e.g. 0.01), the coarsest by that estimate: measured on the body's static sag under
    /// gravity. Two coarse probes (about 800 and 3,200 cells) are solved statically in f64; their
    /// compliance (the work of gravity, `sum m g . u`) taken as `W* + C h^2` (the rate
    /// `tests/cantilever.rs` measures) gives `C`, the limit `W*`, and the cell size where
    /// `|C| h^2 / |W*|` meets the target. The estimate errs on the fine side: the realised error
    /// comes out below the target (measured on rapier's clamped beam: docs/BENCHMARKS.md §8;
    /// `tests/plugin.rs` holds a 2% target there to 2.5%). The body must be held by fixed nodes
    /// (a free body has no static sag).
    AccuracyTarget(f64),
}

/// Nodes held fixed, world frame at spawn.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub enum FixedRegion {
    /// Nodes below this height (m).
    Below(f32),
    /// Nodes inside this box.
    Box {
        /// Lower corner.
        min: Vec3,
        /// Upper corner.
        max: Vec3,
    },
}

/// A region of a body, world frame at spawn.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub enum Region {
    /// A box.
    Box {
        /// Lower corner.
        min: Vec3,
        /// Upper corner.
        max: Vec3,
    },
    /// A ball.
    Sphere {
        /// Centre.
        center: Vec3,
        /// Radius.
        radius: f32,
    },
}

impl Region {
    /// Whether `p` is inside.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let p = DVec3::from(p);
        match *self {
            Region::Box { min, max } => p.cmpge(min.as_dvec3()).all() && p.cmple(max.as_dvec3()).all(),
            Region::Sphere { center, radius } => p.distance(center.as_dvec3()) <= radius as f64,
        }
    }
}

/// What a body is made from.
#[derive(Debug, Clone, Reflect)]
pub enum BodySource {
    /// A closed triangle mesh (vertices that share a position are welded); its attributes
    /// (UVs, colours) are kept in the body's own copy of the mesh.
    Mesh(Handle<Mesh>),
    /// A primitive; its render surface is generated.
    Shape(Shape),
}

/// A cuttable soft body: add it to an entity (with a [`Transform`]) and it is built at the next
/// step. Its mesh goes into the entity's [`Mesh3d`] (replaced by the body's own copy). A source
/// mesh's UVs and vertex colours are kept, through cuts too (a vertex a cut adds copies the
/// attributes of the uncut vertex it came from).
#[derive(Component, Debug, Clone, Reflect)]
#[reflect(Component)]
#[require(Transform)]
pub struct SoftBody {
    /// What it is made from.
    pub source: BodySource,
    /// Its material.
    pub material: Material,
    /// Its resolution.
    pub resolution: Resolution,
    /// One point per cell (fast) or 2x2x2 Gauss points (accurate).
    pub quadrature: Quadrature,
    /// Regions held fixed.
    pub fixed: Vec<FixedRegion>,
    /// Regions with their own Young's modulus (Pa; the Poisson ratio and density stay the
    /// body's): a stiffer tumour inside an organ.
    pub regions: Vec<(Region, f64)>,
    /// Friction coefficient against colliders (combined with the collider's by averaging).
    pub friction: f32,
    /// Triangles of the generated surface per full turn (primitive sources).
    pub surface_segments: u32,
    /// What to do with a mesh that is not closed (default: repair small holes, seams and
    /// flipped triangles, with a warning in the log; refuse a mostly open one).
    pub open_mesh: OpenMeshPolicy,
    /// The colour of the cut faces (linear RGBA, multiplying the material's base colour as
    /// vertex colours do): the tissue's inside. The faces are shaded apart from the skin, with
    /// the cut sheet's own normals.
    pub interior_color: [f32; 4],
    /// Regions whose inside shows in their own colour where a cut passes through them (linear
    /// RGBA, as [`SoftBody::interior_color`]; the last region containing a point wins): a
    /// tumour shows in the cut face.
    pub region_colors: Vec<(Region, [f32; 4])>,
    /// Metres of a cut face per UV unit, where the source mesh has UVs (default
    /// [`DEFAULT_INTERIOR_UV_SCALE`]): the cut faces' UVs are their rest positions projected on
    /// the cut's plane, so a texture of the tissue's inside tiles every this many metres.
    pub interior_uv_scale: f32,
    /// Whether distant parts of the body touch each other (a flap folded onto its own surface;
    /// off by default: it costs a query per surface vertex each step). Other bodies and the
    /// pieces a cut separates touch whatever this says.
    pub self_contact: bool,
}

impl SoftBody {
    fn with_source(source: BodySource) -> Self {
        Self {
            source,
            material: Material::soft_tissue(),
            resolution: Resolution::Cells(5_000),
            quadrature: Quadrature::OnePoint,
            fixed: Vec::new(),
            regions: Vec::new(),
            friction: 0.5,
            self_contact: false,
            surface_segments: 64,
            open_mesh: OpenMeshPolicy::default(),
            interior_color: DEFAULT_INTERIOR_COLOR,
            region_colors: Vec::new(),
            interior_uv_scale: DEFAULT_INTERIOR_UV_SCALE,
        }
    }

    /// Metres of a cut face per UV unit (see [`SoftBody::interior_uv_scale`]).
    #[must_use]
    pub fn with_interior_uv_scale(mut self, metres: f32) -> Self {
        self.interior_uv_scale = metres;
        self
    }

    /// The colour of the cut faces, the tissue's inside (see [`SoftBody::interior_color`]).
    #[must_use]
    pub fn with_interior_color(mut self, color: Color) -> Self {
        self.interior_color = color.to_linear().to_f32_array();
        self
    }

    /// What to do with a mesh that is not closed ([`OpenMeshPolicy::Refuse`] to insist on a
    /// watertight one).
    #[must_use]
    pub fn with_open_mesh(mut self, policy: OpenMeshPolicy) -> Self {
        self.open_mesh = policy;
        self
    }

    /// A body from a closed mesh.
    pub fn from_mesh(mesh: Handle<Mesh>) -> Self {
        Self::with_source(BodySource::Mesh(mesh))
    }

    /// A body from a primitive.
    pub fn from_shape(shape: Shape) -> Self {
        Self::with_source(BodySource::Shape(shape))
    }

    /// Its material.
    #[must_use]
    pub fn with_material(mut self, material: Material) -> Self {
        self.material = material;
        self
    }

    /// Background cell size (m).
    #[must_use]
    pub fn with_cell_size(mut self, h: f64) -> Self {
        self.resolution = Resolution::CellSize(h);
        self
    }

    /// About `n` cells.
    #[must_use]
    pub fn with_cells(mut self, n: usize) -> Self {
        self.resolution = Resolution::Cells(n);
        self
    }

    /// The finest resolution whose step fits `ms` (see [`Resolution::FrameBudgetMs`]).
    #[must_use]
    pub fn with_frame_budget_ms(mut self, ms: f64) -> Self {
        self.resolution = Resolution::FrameBudgetMs(ms);
        self
    }

    /// A resolution whose static-sag error is estimated to stay below `relative_error` (see
    /// [`Resolution::AccuracyTarget`]).
    #[must_use]
    pub fn with_accuracy_target(mut self, relative_error: f64) -> Self {
        self.resolution = Resolution::AccuracyTarget(relative_error);
        self
    }

    /// Holds the nodes below height `y` (world, at spawn).
    #[must_use]
    pub fn fixed_below(mut self, y: f32) -> Self {
        self.fixed.push(FixedRegion::Below(y));
        self
    }

    /// Holds the nodes inside a box (world, at spawn).
    #[must_use]
    pub fn fixed_in_box(mut self, min: Vec3, max: Vec3) -> Self {
        self.fixed.push(FixedRegion::Box { min, max });
        self
    }

    /// A region with its own Young's modulus (Pa), e.g. a tumour ten times stiffer than the
    /// organ around it.
    #[must_use]
    pub fn with_region(mut self, region: Region, youngs_modulus: f64) -> Self {
        self.regions.push((region, youngs_modulus));
        self
    }

    /// The colour a region's inside shows in a cut face (see [`SoftBody::region_colors`]); its
    /// stiffness is [`SoftBody::with_region`]'s.
    #[must_use]
    pub fn with_region_color(mut self, region: Region, color: Color) -> Self {
        self.region_colors.push((region, color.to_linear().to_f32_array()));
        self
    }

    /// Quadrature.
    #[must_use]
    pub fn with_quadrature(mut self, q: Quadrature) -> Self {
        self.quadrature = q;
        self
    }

    /// Lets distant parts of the body touch each other (see [`SoftBody::self_contact`]).
    #[must_use]
    pub fn with_self_contact(mut self, on: bool) -> Self {
        self.self_contact = on;
        self
    }

    /// Friction against colliders and other soft bodies.
    #[must_use]
    pub fn with_friction(mut self, mu: f32) -> Self {
        self.friction = mu;
        self
    }
}

/// The cut faces' default colour (linear RGBA): a deeper red than most tissue's skin, so that a
/// cut shows.
pub const DEFAULT_INTERIOR_COLOR: [f32; 4] = [0.55, 0.12, 0.12, 1.0];

/// The default [`SoftBody::interior_uv_scale`]: a UV unit per 5 cm of cut face.
pub const DEFAULT_INTERIOR_UV_SCALE: f32 = 0.05;

/// Per-body measurements of the last step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Reflect)]
pub struct BodyStats {
    /// What runs the body.
    pub backend: Option<BackendKind>,
    /// Cells (integration points / quadrature points per cell).
    pub cells: usize,
    /// Nodes.
    pub nodes: usize,
    /// Surface vertices.
    pub vertices: usize,
    /// The last step.
    pub step: StepInfo,
    /// Cut detection and topology update in the last step (ms).
    pub cut_ms: f64,
    /// Contact in the last step (ms).
    pub contact_ms: f64,
    /// Surface vertex positions from the nodes after the last step (ms; on the GPU backend from
    /// the displacements the step read back).
    pub surface_ms: f64,
    /// Writeback in the last frame: normals and the mesh's attributes (ms).
    pub writeback_ms: f64,
    /// Bytes a batched upload of the last cut that changed rows moved, and what a full upload
    /// would have.
    pub upload_batched: usize,
    /// See `upload_batched`.
    pub upload_full: usize,
    /// Connected pieces.
    pub pieces: usize,
    /// Whether the body sleeps.
    pub sleeping: bool,
    /// Nodes pushed out of rapier colliders in the last step (counted once per collider), and
    /// nodes held on static colliders.
    pub contacts: usize,
    /// Surface vertices inside another soft body or piece (or, with self contact, a distant
    /// part of their own) in the last step.
    pub soft_contacts: usize,
    /// Render triangles left out of the pieces' meshes after the last cut because their corners
    /// follow two different pieces ([`crate::sim::straddles`]): where a cut severed the body but
    /// left its render surface joined, drawn, they would stretch across the gap.
    pub straddling_triangles: usize,
    /// The farthest any surface vertex moved in one step, over every step since the body was
    /// spawned (m; steps in a frame whose cut renumbered the surface are left out): a body that
    /// is stable under its scene moves a few millimetres a step, one that blows up decimetres.
    pub largest_vertex_step: f32,
    /// Vertex and index bytes the last writeback handed Bevy to upload for the body's meshes
    /// (a mesh asset written is uploaded whole): every frame the body moved on the CPU path,
    /// only after a cut where the device writes the vertex buffers
    /// ([`EfgSettings::surface_on_device`]).
    pub mesh_upload_bytes: u64,
}

/// Totals over all bodies for the last step (a resource, e.g. for a panel).
#[derive(Resource, Debug, Clone, Copy, PartialEq, Default, Reflect)]
#[reflect(Resource)]
pub struct EfgFrameStats {
    /// Bodies simulated.
    pub bodies: usize,
    /// Sum of step times (ms).
    pub step_ms: f64,
    /// Sum of cut times (ms).
    pub cut_ms: f64,
    /// Sum of contact times (ms).
    pub contact_ms: f64,
    /// Contact between soft bodies, all bodies together (ms).
    pub soft_contact_ms: f64,
    /// Most PCG iterations of any body.
    pub iterations: usize,
    /// Bytes uploaded to the GPU (see [`StepInfo::uploaded_bytes`]).
    pub uploaded_bytes: u64,
    /// Bytes read back from the GPU (see [`StepInfo::downloaded_bytes`]).
    pub downloaded_bytes: u64,
}

/// A piece of a body separated by a cut (the body's entity keeps the largest piece).
#[derive(Component, Debug, Clone, Copy, PartialEq, Eq, Reflect)]
#[reflect(Component)]
pub struct EfgFragment {
    /// The body it came from (which simulates it).
    pub body: Entity,
}
