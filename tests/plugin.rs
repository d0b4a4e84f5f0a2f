//! The Bevy plugin in headless apps (`MinimalPlugins`, manual time steps of exactly 1/60 s):
//! spawning, resting on a rapier table, cutting with messages and fragment entities, two-way
//! contact with a dynamic ball, backends, bad input, sleeping, grasping, frame budgets.
#![cfg(all(feature = "plugin", feature = "rapier"))]

mod common;

use std::time::Duration;

use bevy::ecs::message::{Message, MessageCursor, Messages};
use bevy::mesh::{Indices, MeshPlugin, VertexAttributeValues};
use bevy::prelude::*;
use bevy::time::TimeUpdateStrategy;
use bevy::transform::TransformPlugin;
use bevy_efg::Material;
use bevy_efg::plugin::*;
use bevy_efg::prelude::*;
use bevy_rapier3d::prelude::*;

const STEP: Duration = Duration::from_micros(16_667);
const G: f32 = 9.81;

fn app(backend: Backend) -> App {
    app_with(EfgPlugins::default().with_backend(backend))
}

fn app_with(plugins: EfgPlugins) -> App {
    let mut app = App::new();
    app.add_plugins((MinimalPlugins, AssetPlugin::default(), MeshPlugin, TransformPlugin))
        .add_plugins(RapierPhysicsPlugin::<NoUserData>::default().in_fixed_schedule())
        .add_plugins(plugins)
        .insert_resource(TimeUpdateStrategy::ManualDuration(STEP))
        .insert_resource(Time::<Fixed>::from_duration(STEP))
        .insert_resource(TimestepMode::Fixed { dt: STEP.as_secs_f32(), substeps: 1 });
    app.update(); // startup; the first frame has no elapsed time
    app
}

/// Collects the messages of one type over the updates it is polled after.
struct Inbox<M: Message> {
    cursor: MessageCursor<M>,
    got: Vec<M>,
}

impl<M: Message + Clone> Inbox<M> {
    fn new() -> Self {
        Self { cursor: MessageCursor::default(), got: Vec::new() }
    }
    fn poll(&mut self, app: &App) {
        let msgs = app.world().resource::<Messages<M>>();
        self.got.extend(self.cursor.read(msgs).cloned());
    }
}

fn state(app: &mut App, e: Entity) -> &EfgBodyState {
    app.world().get::<EfgBodyState>(e).expect("the body was built")
}

fn lowest(app: &mut App, e: Entity) -> f32 {
    state(app, e).surface_positions().iter().map(|p| p[1]).fold(f32::INFINITY, f32::min)
}

fn index_count(app: &App, h: &Handle<Mesh>) -> usize {
    match app.world().resource::<Assets<Mesh>>().get(h).and_then(|m| m.indices()) {
        Some(Indices::U32(i)) => i.len(),
        Some(Indices::U16(i)) => i.len(),
        None => 0,
    }
}

/// A Bevy mesh's triangles as a `TriMesh` (to validate closedness), its coincident vertices
/// welded: the cut faces have their own copies of their rim vertices (a sharp rim), at the
/// same positions as the skin's.
fn closed_mesh(app: &App, h: &Handle<Mesh>) -> TriMesh {
    let m = app.world().resource::<Assets<Mesh>>().get(h).unwrap();
    let Some(VertexAttributeValues::Float32x3(p)) = m.attribute(Mesh::ATTRIBUTE_POSITION) else { panic!() };
    let Some(Indices::U32(i)) = m.indices() else { panic!("u32 indices") };
    let used: std::collections::BTreeSet<u32> = i.iter().copied().collect();
    let remap: std::collections::HashMap<u32, u32> = used.iter().enumerate().map(|(k, &v)| (v, k as u32)).collect();
    TriMesh::new(
        used.iter().map(|&v| p[v as usize].map(|c| c as f64)).collect(),
        i.chunks_exact(3).map(|t| [remap[&t[0]], remap[&t[1]], remap[&t[2]]]).collect(),
    )
    .welded()
    .0
}

fn mesh_mean_y(app: &App, h: &Handle<Mesh>) -> f32 {
    let meshes = app.world().resource::<Assets<Mesh>>();
    let m = meshes.get(h).unwrap();
    let Some(VertexAttributeValues::Float32x3(p)) = m.attribute(Mesh::ATTRIBUTE_POSITION) else { panic!() };
    let used: Vec<u32> = match m.indices() {
        Some(Indices::U32(i)) => i.clone(),
        _ => panic!("indexed"),
    };
    used.iter().map(|&i| p[i as usize][1]).sum::<f32>() / used.len().max(1) as f32
}

/// Invariant: a body spawned from a Bevy mesh (an icosphere, whose welded surface is closed)
/// falls onto a fixed rapier cuboid, comes to rest on it, and the table then carries its weight.
/// Tolerances: the projection contact leaves the surface within one step's fall under gravity
/// (g dt^2 = 2.7 mm) of the table top, plus 1 mm of elastic settling; the force the body puts on
/// the table, averaged over the last 30 steps, matches the weight within 10% (the body still
/// rings slightly: Rayleigh damping only).
#[test]
fn body_from_mesh_rests_on_a_rapier_table() {
    let mut app = app(Backend::Cpu);
    let table = app
        .world_mut()
        .spawn((Collider::cuboid(0.5, 0.05, 0.5), Transform::from_xyz(0.0, -0.05, 0.0), RigidBody::Fixed))
        .id();
    let mesh = app.world_mut().resource_mut::<Assets<Mesh>>().add(Sphere::new(0.08).mesh().ico(3).unwrap());
    let body =
        app.world_mut().spawn((SoftBody::from_mesh(mesh).with_cells(1500), Transform::from_xyz(0.0, 0.1, 0.0))).id();
    app.update();
    assert!(app.world().get::<EfgBodyState>(body).is_some(), "built in the first step");
    let mass = state(&mut app, body).total_mass() as f32;
    let mut force = Vec::new();
    for k in 0..240 {
        app.update();
        if k % 20 == 0 {
            println!(
                "step {k}: lowest {:.2} mm, table force {:?}",
                lowest(&mut app, body) * 1e3,
                app.world().get::<ContactForce>(table)
            );
        }
        if k >= 210 {
            force.push(app.world().get::<ContactForce>(table).map(|f| f.force.y).unwrap_or(0.0));
        }
    }
    let low = lowest(&mut app, body);
    let mean = force.iter().sum::<f32>() / force.len() as f32;
    println!(
        "lowest vertex {:.2} mm from the table top; table force {mean:.3} N against weight {:.3} N",
        low * 1e3,
        mass * G
    );
    assert!(low > -0.0027 - 0.001 && low < 0.001 + 0.0027, "lowest vertex at {low} m");
    // the force on the table is downward (the body pushes it down)
    assert!((-mean - mass * G).abs() < 0.1 * mass * G, "table carries {mean} N, weight {} N", mass * G);
}

/// Invariant: a soft block (8 x 4 x 8 cm, 30 kPa, 1 cm cells) dropped 1 mm onto a fixed rapier
/// table rests on it at its own height: after 3 s its top lies 40 mm above the table less its
/// static sag under its own weight (rho g H^2 / 2E = 0.26 mm, uniaxial), within one step's fall
/// under gravity (g dt^2 = 2.7 mm) and 1 mm of the faces' own bending; and the table carries its
/// weight within 10% (mean over the last 30 steps). Before the nodes touching a static collider
/// were held through the step, the block's node layers piled up at the table one after another
/// and its top ended 14 mm low, whatever its stiffness.
#[test]
fn a_block_resting_on_a_rapier_table_keeps_its_height() {
    block_on_a_table(Backend::Cpu);
}

/// The same on the GPU backend (its held nodes' forces measured on the CPU from the readback).
#[test]
fn a_block_resting_on_a_rapier_table_keeps_its_height_on_the_gpu() {
    if no_gpu(&app(Backend::Gpu)) {
        return;
    }
    block_on_a_table(Backend::Gpu);
}

fn block_on_a_table(backend: Backend) {
    let settings = EfgSettings { backend, allow_software_gpu: true, ..default() };
    let mut app = app_with(EfgPlugins::default().with_settings(settings));
    let table = app
        .world_mut()
        .spawn((Collider::cuboid(0.5, 0.05, 0.5), Transform::from_xyz(0.0, -0.05, 0.0), RigidBody::Fixed))
        .id();
    let (e, rho, height) = (3e4, 1000.0, 0.04);
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.04, 0.001, -0.04], max: [0.04, 0.001 + height, 0.04] })
                .with_material(Material::new(e, 0.3, rho).with_damping(8.0, 0.0))
                .with_cell_size(0.01),
        )
        .id();
    app.update();
    assert_eq!(state(&mut app, body).backend() == BackendKind::Gpu, backend == Backend::Gpu);
    let mass = state(&mut app, body).total_mass() as f32;
    for _ in 0..150 {
        app.update();
    }
    let force = mean_over(&mut app, 30, |app| app.world().get::<ContactForce>(table).map_or(0.0, |f| -f.force.y));
    let p = state(&mut app, body).surface_positions();
    let top = p.iter().map(|p| p[1]).fold(f32::MIN, f32::max);
    let bottom = p.iter().map(|p| p[1]).fold(f32::MAX, f32::min);
    let sag = (rho * G as f64 * height * height / (2.0 * e)) as f32;
    println!(
        "{backend:?}: top {:.2} mm, bottom {:.2} mm (expected top {:.2} mm); table carries {force:.3} N of {:.3} N",
        top * 1e3,
        bottom * 1e3,
        (height as f32 - sag) * 1e3,
        mass * G
    );
    assert!((top - (height as f32 - sag)).abs() < 0.0027 + 0.001, "top at {top} m");
    assert!(bottom > -0.0027 - 0.001, "the block sank {bottom} m into the table");
    assert!((force - mass * G).abs() < 0.1 * mass * G, "table carries {force} N of {} N", mass * G);
    // the resting nodes count as contacts (they are held, not pushed out)
    assert!(state(&mut app, body).stats().contacts > 0, "no contacts counted at rest");
}

/// Invariant: a kinematic blade moved down through a box fixed on its left emits a cut message,
/// changes the body mesh's index count (the surface is split and capped: both pieces' meshes are
/// closed), and separates the right part as its own entity, which
/// falls (its vertices' mean height drops by more than 5 cm in the 0.5 s after the cut; free
/// fall would be 1.2 m, and Rayleigh damping slows it).
/// A scalpel (a blade along z on a kinematic rapier body) at `x`, moved from y = 0.1 down to
/// y = -0.1 over 30 frames, `each` called after every frame; returns the tool.
fn blade_down_at(app: &mut App, x: f32, mut each: impl FnMut(&App)) -> Entity {
    let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
    let tool = app
        .world_mut()
        .spawn((CuttingTool::new(blade), RigidBody::KinematicPositionBased, Transform::from_xyz(x, 0.1, 0.0)))
        .id();
    for k in 0..30 {
        app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.1 - 0.2 * (k as f32 + 1.0) / 30.0;
        app.update();
        each(app);
    }
    tool
}

/// Invariant: the cut face of a body whose source mesh has UVs gets UVs of its own, its rest
/// positions projected on the cut's plane at `interior_uv_scale` metres per unit, so a flat face
/// maps without distortion: each cap triangle's UV area times the scale squared equals its area.
/// Tolerance: every cap triangle within 1% (no gravity, so the body is at rest and its faces now
/// are its faces at rest; f32 positions and UVs are good to ~1e-6 of these areas). Copies of the
/// origins' UVs, as before, give areas unrelated to the face's; a frame chosen per vertex by the
/// least aligned axis, as first written, flipped between two near-ties on the straight face (148
/// of 271 within 0.8-1.25). The blade turned 45 degrees ties two axes (the frame's axis is now
/// chosen once per face; chosen per vertex by the dominant component it passed here as well, the
/// tie breaking the same way at every vertex, so this case guards rather than discriminates).
#[test]
fn the_cut_face_gets_its_own_undistorted_uvs() {
    // a blade across x, and one turned 45 degrees about y: its face's normal ties x and z
    for turn in [0.0f32, 45.0] {
        // no gravity: the body stays at rest, so its faces now are its faces at rest
        let settings = EfgSettings { gravity: Vec3::ZERO, ..default() };
        let mut app = app_with(EfgPlugins::default().with_settings(settings));
        let mesh = app.world_mut().resource_mut::<Assets<Mesh>>().add(Sphere::new(0.08).mesh().ico(3).unwrap());
        let scale = 0.02;
        let body = app
            .world_mut()
            .spawn(
                SoftBody::from_mesh(mesh)
                    .with_cells(1500)
                    .with_interior_uv_scale(scale)
                    .fixed_in_box(Vec3::new(-0.2, -0.2, -0.2), Vec3::new(-0.04, 0.2, 0.2)),
            )
            .id();
        app.update();
        let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
        let tool = app
            .world_mut()
            .spawn((
                CuttingTool::new(blade),
                RigidBody::KinematicPositionBased,
                Transform::from_xyz(0.02, 0.1, 0.0).with_rotation(Quat::from_rotation_y(turn.to_radians())),
            ))
            .id();
        for k in 0..30 {
            app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.1 - 0.2 * (k as f32 + 1.0) / 30.0;
            app.update();
        }
        let handle = state(&mut app, body).mesh().clone();
        let m = app.world().resource::<Assets<Mesh>>().get(&handle).unwrap();
        let Some(VertexAttributeValues::Float32x4(colors)) = m.attribute(Mesh::ATTRIBUTE_COLOR) else {
            panic!("colours")
        };
        let Some(VertexAttributeValues::Float32x2(uv)) = m.attribute(Mesh::ATTRIBUTE_UV_0) else { panic!("UVs") };
        let Some(VertexAttributeValues::Float32x3(pos)) = m.attribute(Mesh::ATTRIBUTE_POSITION) else { panic!() };
        let Some(Indices::U32(idx)) = m.indices() else { panic!() };
        let is_cap = |v: u32| colors[v as usize] == DEFAULT_INTERIOR_COLOR;
        let mut ratios: Vec<f32> = idx
            .chunks(3)
            .filter(|t| t.iter().all(|&v| is_cap(v)))
            .filter_map(|t| {
                let p = t.iter().map(|&v| Vec3::from(pos[v as usize])).collect::<Vec<_>>();
                let q = t.iter().map(|&v| Vec2::from(uv[v as usize])).collect::<Vec<_>>();
                let area = 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length();
                let uv_area = 0.5 * (q[1] - q[0]).perp_dot(q[2] - q[0]).abs() * scale * scale;
                (area > 1e-7).then_some(uv_area / area)
            })
            .collect();
        ratios.sort_by(f32::total_cmp);
        assert!(ratios.len() >= 10, "turned {turn}: cap triangles: {}", ratios.len());
        let good = ratios.iter().filter(|r| (0.99..=1.01).contains(*r)).count();
        println!(
            "blade turned {turn} degrees: cap triangles {}, UV area / area: median {:.4}, min {:.4}, max {:.4}; {good} within 1%",
            ratios.len(),
            ratios[ratios.len() / 2],
            ratios[0],
            ratios[ratios.len() - 1]
        );
        assert_eq!(good, ratios.len(), "turned {turn}: distorted cut-face UVs: {good} of {} within 1%", ratios.len());
    }
}

/// A body with a UV scale that is not a length is refused with an error, not built.
#[test]
fn a_bad_interior_uv_scale_is_refused() {
    let mut app = app(Backend::Cpu);
    let mut refused = Inbox::<BodySpawnFailed>::new();
    for bad in [0.0, -1.0, f32::NAN] {
        let e = app
            .world_mut()
            .spawn(
                SoftBody::from_shape(Shape::Sphere { center: [0.0; 3], radius: 0.05 })
                    .with_cells(500)
                    .with_interior_uv_scale(bad),
            )
            .id();
        app.update();
        refused.poll(&app);
        assert!(app.world().get::<EfgBodyState>(e).is_none(), "built with UV scale {bad}");
    }
    assert_eq!(refused.got.len(), 3, "{:?}", refused.got.len());
}

#[test]
fn blade_cuts_off_a_fragment_entity_that_falls() {
    let mut app = app(Backend::Cpu);
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.1, -0.05, -0.05], max: [0.1, 0.05, 0.05] })
                .with_cell_size(0.0125)
                .fixed_in_box(Vec3::new(-0.2, -0.2, -0.2), Vec3::new(-0.08, 0.2, 0.2)),
        )
        .id();
    app.update();
    let mesh = state(&mut app, body).mesh().clone();
    let before = index_count(&app, &mesh);
    let mut cuts = Inbox::<BodyCut>::new();
    let mut seps = Inbox::<FragmentSeparated>::new();
    let tool = blade_down_at(&mut app, 0.03, |app| {
        cuts.poll(app);
        seps.poll(app);
    });
    assert!(!cuts.got.is_empty(), "cut messages");
    assert!(cuts.got.iter().all(|c| c.body == body && c.tool == tool));
    assert_eq!(cuts.got.last().unwrap().pieces, 2, "the box is in two pieces");
    assert_eq!(seps.got.len(), 1, "one fragment separated: {:?}", seps.got);
    let frag = seps.got[0].fragment;
    assert_eq!(app.world().get::<EfgFragment>(frag).unwrap().body, body);
    let fmesh = app.world().get::<Mesh3d>(frag).unwrap().0.clone();
    let (after, fcount) = (index_count(&app, &mesh), index_count(&app, &fmesh));
    println!("indices: {before} before, {after} body + {fcount} fragment after");
    assert!(after != before && fcount > 0, "the body's index count changed and the fragment has triangles");
    // both pieces' meshes are closed surfaces (the cut split the surface and capped each side)
    for h in [&mesh, &fmesh] {
        closed_mesh(&app, h).validate().expect("a closed, oriented piece");
    }
    // the cut face: vertices of its own, in the interior colour, shaded flat with the face's
    // normal, apart from the skin's at the rim (a sharp edge, not the skin's normals smeared
    // over it): at least 90% of them within 25 degrees of the face's mean normal, and at least
    // 90% of the rim's copies more than 25 degrees from the skin vertex at the same place
    let m = app.world().resource::<Assets<Mesh>>().get(&mesh).unwrap();
    let Some(VertexAttributeValues::Float32x4(colors)) = m.attribute(Mesh::ATTRIBUTE_COLOR) else {
        panic!("the generated mesh has colours")
    };
    let Some(VertexAttributeValues::Float32x3(normals)) = m.attribute(Mesh::ATTRIBUTE_NORMAL) else { panic!() };
    let Some(VertexAttributeValues::Float32x3(pos)) = m.attribute(Mesh::ATTRIBUTE_POSITION) else { panic!() };
    let Some(Indices::U32(idx)) = m.indices() else { panic!() };
    let used: std::collections::BTreeSet<u32> = idx.iter().copied().collect();
    let is_cap = |v: u32| colors[v as usize] == bevy_efg::plugin::DEFAULT_INTERIOR_COLOR;
    let cap: Vec<u32> = used.iter().copied().filter(|&v| is_cap(v)).collect();
    assert!(!cap.is_empty(), "the cut face has vertices in the interior colour");
    let n = |v: u32| Vec3::from(normals[v as usize]);
    let mean = cap.iter().map(|&v| n(v)).sum::<Vec3>().normalize();
    let flat = cap.iter().filter(|&&v| n(v).dot(mean) > 25f32.to_radians().cos()).count();
    let skin_at: std::collections::HashMap<[u32; 3], u32> =
        used.iter().copied().filter(|&v| !is_cap(v)).map(|v| (pos[v as usize].map(f32::to_bits), v)).collect();
    let rim: Vec<(u32, u32)> =
        cap.iter().filter_map(|&v| skin_at.get(&pos[v as usize].map(f32::to_bits)).map(|&s| (v, s))).collect();
    let sharp = rim.iter().filter(|(c, s)| n(*c).dot(n(*s)) < 25f32.to_radians().cos()).count();
    println!(
        "cut face: {} vertices of the body's {} ({flat} within 25 degrees of its mean normal {mean:?}); rim: {sharp} of {} \
         copies sharp against the skin",
        cap.len(),
        used.len(),
        rim.len()
    );
    assert!(flat * 10 >= cap.len() * 9, "the face is not shaded flat: {flat} of {}", cap.len());
    assert!(!rim.is_empty() && sharp * 10 >= rim.len() * 9, "the rim is smeared: {sharp} of {}", rim.len());
    let y0 = mesh_mean_y(&app, &fmesh);
    for _ in 0..30 {
        app.update();
    }
    let y1 = mesh_mean_y(&app, &fmesh);
    println!("fragment mean height: {y0:.4} -> {y1:.4} m");
    assert!(y0 - y1 > 0.05, "the fragment fell {} m", y0 - y1);
}

/// Ball radius (m): three cells of the organ, so that the ball cannot slip between its nodes.
const R: f32 = 0.06;

/// Runs a 0.2 kg ball (radius 6 cm, restitution 0.6) dropped from 5 cm above a surface at y = 0:
/// the soft organ's top, or a rigid floor. Returns (the highest point of the ball after its first
/// bounce, the lowest the organ's top went, the mean force the organ put on the ball over the last
/// 30 steps).
fn drop_ball(soft: bool) -> (f32, f32, f32) {
    let mut app = app(Backend::Cpu);
    if soft {
        app.world_mut().spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.15, -0.1, -0.15], max: [0.15, 0.0, 0.15] })
                .with_cell_size(0.02)
                .with_material(Material::new(5e4, 0.4, 1000.0).with_damping(0.5, 0.01))
                .fixed_below(-0.095),
        );
    } else {
        app.world_mut().spawn((
            Collider::cuboid(0.15, 0.05, 0.15),
            Transform::from_xyz(0.0, -0.05, 0.0),
            RigidBody::Fixed,
            Restitution { coefficient: 0.6, combine_rule: CoefficientCombineRule::Max },
        ));
    }
    let ball = app
        .world_mut()
        .spawn((
            RigidBody::Dynamic,
            Collider::ball(R),
            ColliderMassProperties::Mass(0.2),
            Restitution { coefficient: 0.6, combine_rule: CoefficientCombineRule::Max },
            Transform::from_xyz(0.0, R + 0.05, 0.0),
            Velocity::zero(),
        ))
        .id();
    let (mut touched, mut rising, mut apex, mut dent, mut force) =
        (false, false, f32::NEG_INFINITY, 0.0f32, Vec::new());
    for k in 0..300 {
        app.update();
        let y = app.world().get::<Transform>(ball).unwrap().translation.y;
        let vy = app.world().get::<Velocity>(ball).unwrap().linear.y;
        if y < R + 0.005 {
            touched = true;
        }
        if touched && vy > 0.0 {
            rising = true;
        }
        if rising && apex == f32::NEG_INFINITY && vy <= 0.0 {
            apex = y - R; // the ball's lowest point at the top of its first bounce
        }
        if soft {
            let mut q = app.world_mut().query::<&EfgBodyState>();
            let top = q
                .iter(app.world())
                .next()
                .unwrap()
                .surface_positions()
                .iter()
                .filter(|p| p[0].abs() < 0.02 && p[2].abs() < 0.02)
                .map(|p| p[1])
                .fold(f32::NEG_INFINITY, f32::max);
            dent = dent.min(top);
            if k >= 270 {
                force.push(app.world().get::<ContactForce>(ball).map(|f| f.force.y).unwrap_or(0.0));
            }
        }
    }
    let mean = force.iter().sum::<f32>() / force.len().max(1) as f32;
    (apex, dent, mean)
}

/// Invariant: two-way coupling. A dynamic ball dropped on the organ dents it (the top goes down by
/// more than 2 mm), bounces back less than off a rigid floor with the same restitution (the
/// tissue absorbs energy), and at rest the force the organ reports on the ball equals its
/// weight within 10% (the momentum the contact takes from the organ is given to the ball).
#[test]
fn ball_on_organ_dents_it_and_bounces_less_than_off_a_rigid_floor() {
    let (soft_apex, dent, force) = drop_ball(true);
    let (rigid_apex, ..) = drop_ball(false);
    let weight = 0.2 * G;
    println!(
        "bounce: {:.1} mm off the organ, {:.1} mm off the floor; dent {:.1} mm; force on the ball {force:.3} N (weight {weight:.3} N)",
        soft_apex * 1e3,
        rigid_apex * 1e3,
        -dent * 1e3
    );
    assert!(dent < -0.002, "the organ was dented: top at {dent} m");
    assert!(rigid_apex > 0.01, "the rigid floor bounced the ball: apex {rigid_apex}");
    assert!(soft_apex < rigid_apex, "organ bounce {soft_apex} m vs rigid {rigid_apex} m");
    assert!((force - weight).abs() < 0.1 * weight, "organ holds the ball with {force} N, weight {weight} N");
}

/// Invariant: with `Backend::Auto` the body runs on the GPU only where a hardware adapter was
/// found; otherwise (no adapter, or a software one) on the CPU, and `EfgGpu::note` says why.
#[test]
fn auto_backend_falls_back_to_the_cpu_and_says_why() {
    let mut app = app(Backend::Auto);
    let body = app
        .world_mut()
        .spawn(SoftBody::from_shape(Shape::Sphere { center: [0.0; 3], radius: 0.05 }).with_cells(500))
        .id();
    let mut ready = Inbox::<BodyReady>::new();
    app.update();
    ready.poll(&app);
    let gpu = app.world().resource::<EfgGpu>().clone();
    let hardware = gpu.context.as_ref().is_some_and(|c| c.adapter.device_type != wgpu::DeviceType::Cpu);
    let kind = state(&mut app, body).backend();
    println!("adapter: {}; backend {kind:?}", gpu.note);
    assert!(!gpu.note.is_empty());
    assert_eq!(ready.got.len(), 1);
    assert_eq!(kind, if hardware { BackendKind::Gpu } else { BackendKind::CpuF32 });
}

/// Invariant: the GPU backend inside a Bevy app agrees with the CPU f32 one: 30 steps of a
/// sagging beam, surface positions within 1% of the largest displacement, with Jacobi and with
/// the multigrid V-cycle on both. (The kernels agree to 5e-4 per step, see tests/gpu.rs; 30
/// steps of PCG to 1e-3 in f32 in two different summation orders drift further apart, so 1% is
/// the stated bound. Both backends are pinned to one preconditioner: the automatic choice is
/// timed, and two choices give different answers at the same tolerance.) Halfway the
/// solver settings change, which rebuilds the GPU body's solver. Runs on whatever
/// adapter wgpu finds; with none it says so and returns, unless EFG_REQUIRE_GPU=1.
#[test]
fn gpu_backend_in_an_app_agrees_with_the_cpu() {
    let probe = app(Backend::Gpu);
    if no_gpu(&probe) {
        return;
    }
    drop(probe);
    let run = |backend: Backend, pre: Preconditioner| {
        let mut settings = EfgSettings { backend, allow_software_gpu: true, ..default() };
        settings.sleep.enabled = false;
        settings.solver.preconditioner = pre;
        let mut app = app_with(EfgPlugins::default().with_settings(settings));
        let body = app
            .world_mut()
            .spawn(
                SoftBody::from_shape(Shape::Cuboid { min: [0.0, -0.02, -0.02], max: [0.2, 0.02, 0.02] })
                    .with_cell_size(0.01)
                    .fixed_in_box(Vec3::splat(-1.0), Vec3::new(0.001, 1.0, 1.0)),
            )
            .id();
        for k in 0..31 {
            if k == 15 {
                // the solver settings change (as from the panel): the GPU body's solver is
                // rebuilt mid-run, carrying its state (it used to come back without stiffness)
                app.world_mut().resource_mut::<EfgSettings>().set_changed();
            }
            app.update();
        }
        let what = app.world_mut().get_mut::<EfgBodyState>(body).expect("built").preconditioner();
        let s = state(&mut app, body);
        (s.backend(), s.surface_positions().to_vec(), what)
    };
    for pre in [Preconditioner::Jacobi, Preconditioner::Multigrid] {
        let (kg, xg, wg) = run(Backend::Gpu, pre);
        let (kc, xc, wc) = run(Backend::Cpu, pre);
        assert_eq!((kg, kc), (BackendKind::Gpu, BackendKind::CpuF32));
        let mg = pre == Preconditioner::Multigrid;
        assert_eq!(wg.starts_with("multigrid (GPU)"), mg, "GPU: {wg}");
        assert_eq!(wc.starts_with("multigrid"), mg, "CPU: {wc}");
        let diff = xg.iter().zip(&xc).map(|(a, b)| Vec3::from(*a).distance(Vec3::from(*b))).fold(0.0f32, f32::max);
        let sag = xc.iter().map(|p| -p[1] - 0.02).fold(0.0f32, f32::max).max(1e-6);
        println!("{pre:?}: GPU ({wg}) vs CPU ({wc}) after 30 steps: max difference {diff:.2e} m, tip sag ~{sag:.2e} m");
        assert!(diff < 0.01 * sag.max(1e-3), "{pre:?}: difference {diff} m");
    }
}

/// Invariant: one GPU round trip a frame. A block resting on a rapier table on the GPU backend:
/// every frame reads back one step's worth (displacements, velocities and the solve's scalars:
/// 24 B a node + 64) per solve, the contact working from that same readback; a step is solved a
/// second time only where its learned iteration budget ran out before the tolerance (as the
/// block lands: at most 5 of the 57 frames here); and the contact's corrections go up node by
/// node, so a frame uploads less than half of a whole state (24 B a node: what the correction
/// used to upload), here the table's layer of nodes.
#[test]
fn the_gpu_frame_reads_back_once_and_uploads_only_corrected_nodes() {
    let mut settings = EfgSettings { backend: Backend::Gpu, allow_software_gpu: true, ..default() };
    settings.sleep.enabled = false;
    let mut app = app_with(EfgPlugins::default().with_settings(settings));
    if no_gpu(&app) {
        return;
    }
    app.world_mut().spawn((Collider::cuboid(0.5, 0.05, 0.5), Transform::from_xyz(0.0, -0.05, 0.0), RigidBody::Fixed));
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.04, 0.001, -0.04], max: [0.04, 0.041, 0.04] })
                .with_material(Material::new(3e4, 0.3, 1000.0).with_damping(8.0, 0.0))
                .with_cell_size(0.01),
        )
        .id();
    app.update();
    assert_eq!(state(&mut app, body).backend(), BackendKind::Gpu);
    let n = state(&mut app, body).stats().nodes as u64;
    let (mut touching, mut log, mut solved_again) = (0, Vec::new(), 0);
    let one = 24 * n + 64;
    for k in 0..60 {
        app.update();
        let f = *app.world().resource::<EfgFrameStats>();
        let contacts = state(&mut app, body).stats().contacts;
        if k > 2 {
            assert!(
                f.downloaded_bytes.is_multiple_of(one) && f.downloaded_bytes > 0,
                "frame {k}: readbacks of u, v and the scalars"
            );
            solved_again += usize::from(f.downloaded_bytes > one);
        }
        if contacts > 0 {
            touching += 1;
            log.push((contacts, f.uploaded_bytes));
        }
    }
    println!(
        "{n} nodes; frames touching {touching}; frames solved again {solved_again}; (contacts, bytes up the next frame): {log:?}"
    );
    assert!(touching > 20, "the block rests on the table");
    assert!(solved_again <= 5, "{solved_again} of 57 frames read back more than once");
    // a frame's upload carries the corrections of the frame before
    for w in log.windows(2).skip(1) {
        assert!(w[1].1 < 12 * n, "uploaded {} B, a whole state is {} B", w[1].1, 24 * n);
    }
}

/// Invariant: bad input at spawn time (an open mesh, a Poisson ratio of 0.5) gives each bad
/// entity a `BodySpawnFailed` message with the reason and no simulation; a good body in the same
/// app is built and keeps stepping.
#[test]
fn bad_input_at_spawn_is_refused_per_entity() {
    let mut app = app(Backend::Cpu);
    let open = Mesh::new(bevy::mesh::PrimitiveTopology::TriangleList, bevy::asset::RenderAssetUsages::default())
        .with_inserted_attribute(Mesh::ATTRIBUTE_POSITION, vec![[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
        .with_inserted_indices(Indices::U32(vec![0, 1, 2]));
    let open = app.world_mut().resource_mut::<Assets<Mesh>>().add(open);
    let a = app.world_mut().spawn(SoftBody::from_mesh(open)).id();
    let b = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Sphere { center: [0.0; 3], radius: 0.05 })
                .with_material(Material::new(1e4, 0.5, 1000.0)),
        )
        .id();
    let nan = app
        .world_mut()
        .spawn((
            SoftBody::from_shape(Shape::Sphere { center: [0.0; 3], radius: 0.05 }),
            Transform::from_xyz(f32::NAN, 0.0, 0.0),
        ))
        .id();
    let good = app
        .world_mut()
        .spawn(SoftBody::from_shape(Shape::Sphere { center: [0.0; 3], radius: 0.05 }).with_cells(300))
        .id();
    let mut failed = Inbox::<BodySpawnFailed>::new();
    for _ in 0..3 {
        app.update();
        failed.poll(&app);
    }
    let mut who: Vec<Entity> = failed.got.iter().map(|f| f.entity).collect();
    who.sort();
    let mut want = vec![a, b, nan];
    want.sort();
    for f in &failed.got {
        println!("refused {}: {}", f.entity, f.error);
    }
    assert_eq!(who, want, "exactly the three bad bodies were refused, once each");
    for e in [a, b, nan] {
        assert!(app.world().get::<EfgBodyState>(e).is_none());
    }
    assert!(state(&mut app, good).stats().step.iterations > 0, "the good body steps");
}

/// Invariant: a mesh as users bring it, with a hole (an icosphere missing the triangles around
/// one vertex), spawns through the plugin as the closed one does (same cells to within 0.5%:
/// the hole is under 0.2% of the surface) and steps; with `OpenMeshPolicy::Refuse` the same mesh
/// is refused with a `BodySpawnFailed` naming the open mesh.
#[test]
fn a_mesh_with_a_hole_spawns_and_refuse_refuses_it() {
    let mut app = app(Backend::Cpu);
    let sphere = Sphere::new(0.08).mesh().ico(4).unwrap();
    let mut holed = sphere.clone();
    let Some(Indices::U32(idx)) = holed.indices().cloned() else { panic!("u32 indices") };
    // the icosphere's vertex 0 and the triangles around it, gone
    let kept: Vec<u32> = idx.chunks_exact(3).filter(|t| !t.contains(&0)).flatten().copied().collect();
    assert!(kept.len() < idx.len());
    holed.insert_indices(Indices::U32(kept));
    let (closed, holed) = {
        let mut meshes = app.world_mut().resource_mut::<Assets<Mesh>>();
        (meshes.add(sphere), meshes.add(holed))
    };
    let a = app.world_mut().spawn(SoftBody::from_mesh(closed).with_cells(1500)).id();
    let b = app.world_mut().spawn(SoftBody::from_mesh(holed.clone()).with_cells(1500)).id();
    let c =
        app.world_mut().spawn(SoftBody::from_mesh(holed).with_cells(1500).with_open_mesh(OpenMeshPolicy::Refuse)).id();
    let mut failed = Inbox::<BodySpawnFailed>::new();
    for _ in 0..3 {
        app.update();
        failed.poll(&app);
    }
    let (ca, cb) = (state(&mut app, a).stats().cells, state(&mut app, b).stats().cells);
    println!("closed: {ca} cells, with a hole: {cb} cells");
    assert!((cb as f64 / ca as f64 - 1.0).abs() < 5e-3, "{ca} vs {cb}");
    assert!(state(&mut app, b).stats().step.iterations > 0, "it steps");
    assert_eq!(failed.got.len(), 1);
    assert_eq!(failed.got[0].entity, c);
    println!("refused: {}", failed.got[0].error);
    assert!(matches!(failed.got[0].error, EfgError::OpenMesh { .. }), "{}", failed.got[0].error);
}

/// Invariant: a body at rest falls asleep (its step is no longer run: the stats stop changing)
/// and a tool sweeping into it wakes it.
#[test]
fn a_body_at_rest_sleeps_until_a_tool_touches_it() {
    let mut app = app(Backend::Cpu);
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.05; 3], max: [0.05; 3] })
                .with_cell_size(0.01)
                .with_material(Material::soft_tissue().with_damping(20.0, 0.0))
                .fixed_below(0.0),
        )
        .id();
    let mut slept_at = None;
    for k in 0..600 {
        app.update();
        if state(&mut app, body).stats().sleeping {
            slept_at = Some(k);
            break;
        }
    }
    let slept_at = slept_at.expect("the body fell asleep within 10 s");
    println!("asleep after {slept_at} steps");
    let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
    let tool = app.world_mut().spawn((CuttingTool::new(blade), Transform::from_xyz(0.0, 0.2, 0.0))).id();
    for _ in 0..5 {
        app.update();
        assert!(state(&mut app, body).stats().sleeping, "asleep while the tool is away");
    }
    for k in 0..10 {
        app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.2 - 0.02 * (k as f32 + 1.0);
        app.update();
    }
    assert!(!state(&mut app, body).stats().sleeping, "the cut woke the body");
}

/// A 10 cm block of 1 cm cells centred at the origin, fixed at its base.
fn spawn_fixed_block(app: &mut App) -> Entity {
    app.world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.05, -0.05, -0.05], max: [0.05, 0.05, 0.05] })
                .with_cell_size(0.01)
                .fixed_below(-0.045),
        )
        .id()
}

/// Invariant: forceps closed on the top of a body fixed at its base and lifted by 2 cm pull the
/// surface under them up by more than 1 cm (the grasped nodes follow exactly; the surface around
/// them interpolates); opening releases the nodes.
#[test]
fn forceps_pinch_and_pull() {
    let mut app = app(Backend::Cpu);
    let body = spawn_fixed_block(&mut app);
    let forceps = app.world_mut().spawn((Grasper::new(0.015), Transform::from_xyz(0.0, 0.05, 0.0))).id();
    app.update();
    let top0 = top_centre(&mut app, body);
    app.world_mut().get_mut::<Grasper>(forceps).unwrap().closed = true;
    for k in 0..20 {
        app.world_mut().get_mut::<Transform>(forceps).unwrap().translation.y = 0.05 + 0.02 * (k as f32 + 1.0) / 20.0;
        app.update();
    }
    let held = app.world().get::<Grasper>(forceps).unwrap().held_nodes();
    let top1 = top_centre(&mut app, body);
    println!("forceps hold {held} nodes; top centre {top0:.4} -> {top1:.4} m");
    assert!(held > 0);
    assert!(top1 - top0 > 0.01, "the surface rose {} m", top1 - top0);
    app.world_mut().get_mut::<Grasper>(forceps).unwrap().closed = false;
    app.update();
    assert_eq!(app.world().get::<Grasper>(forceps).unwrap().held_nodes(), 0);
}

/// Forceps of grasp radius `radius` closed on the top centre of `body` and raised 6 cm over
/// 60 frames, then held there 60 more; returns the nodes they hold at the end.
fn lift_by_forceps(app: &mut App, body: Entity, radius: f32) -> usize {
    let top = top_centre(app, body);
    let forceps = app.world_mut().spawn((Grasper::new(radius), Transform::from_xyz(0.0, top, 0.0))).id();
    app.update();
    app.world_mut().get_mut::<Grasper>(forceps).unwrap().closed = true;
    for k in 0..120 {
        let rise = 0.06 * ((k as f32 + 1.0) / 60.0).min(1.0);
        app.world_mut().get_mut::<Transform>(forceps).unwrap().translation.y = top + rise;
        app.update();
    }
    app.world().get::<Grasper>(forceps).unwrap().held_nodes()
}

/// Invariant: forceps that grasp a soft body resting on a rapier table by the middle of its top
/// and rise 6 cm lift it clear of the table: afterwards nothing of it touches the table (no
/// contacts, no held nodes) and its lowest surface point is at least 2 cm above the table's top.
/// The body is an ellipsoid from a mesh (10 x 6 x 8 cm, 30 kPa, 1 cm cells: its nodes lie
/// outside its surface by varied offsets, as an organ's do). Tolerance: the forceps rose 60 mm;
/// hanging from them the body stretches by a few mm under its weight and its rim sags below its
/// grasped middle by less than its 5 cm half length; 20 mm leaves room for both. Before, a node
/// the tissue pulled off the table was held on it again at once (it still lay in the table by
/// its offset, to round-off), so part of the bottom stayed on the table for good and the body
/// was stretched between it and the forceps: lowest point 3.0 mm, 6 nodes still held (in
/// `tumor_resection`: the lifted piece's spikes).
#[test]
fn forceps_lift_a_body_clear_of_a_rapier_table() {
    let mut app = app(Backend::Cpu);
    app.world_mut().spawn((Collider::cuboid(0.5, 0.05, 0.5), Transform::from_xyz(0.0, -0.05, 0.0), RigidBody::Fixed));
    let mesh = app.world_mut().resource_mut::<Assets<Mesh>>().add(Sphere::new(1.0).mesh().ico(4).unwrap());
    let body = app
        .world_mut()
        .spawn((
            SoftBody::from_mesh(mesh)
                .with_material(Material::new(3e4, 0.3, 1000.0).with_damping(8.0, 0.0))
                .with_cell_size(0.01)
                .with_friction(0.6),
            Transform::from_xyz(0.0, 0.031, 0.0).with_scale(Vec3::new(0.05, 0.03, 0.04)),
        ))
        .id();
    for _ in 0..60 {
        app.update();
    }
    let rested = lowest(&mut app, body);
    let resting = state(&mut app, body).stats().contacts;
    let held = lift_by_forceps(&mut app, body, 0.012);
    let low = lowest(&mut app, body);
    let contacts = state(&mut app, body).stats().contacts;
    println!(
        "resting: lowest {:.2} mm, {resting} contacts; lifted 60 mm by {held} held nodes: lowest {:.2} mm, {contacts} contacts",
        rested * 1e3,
        low * 1e3
    );
    assert!(resting > 0, "the body did not rest on the table");
    assert!(held > 0, "the forceps hold nothing");
    assert_eq!(contacts, 0, "nodes still touch or are held on the table");
    assert!(low > 0.02, "the body's lowest point is {low} m above the table");
}

/// Invariant: the same lift off a soft body: forceps grasp an ellipsoid (6 x 3 x 5 cm) resting
/// on a soft block and rise 6 cm; afterwards the ellipsoid holds on nothing (no soft contacts)
/// and its lowest point is at least 2 cm above the block's top (tolerance as in
/// `forceps_lift_a_body_clear_of_a_rapier_table`).
#[test]
fn forceps_lift_a_body_clear_of_a_soft_block() {
    let mut settings = EfgSettings { gravity: Vec3::new(0.0, -G, 0.0), ..default() };
    settings.soft_contact.enabled = true;
    let mut app = app_with(EfgPlugins::default().with_settings(settings));
    let (_, lower, material) = soft_block_on_table(&mut app);
    let mesh = app.world_mut().resource_mut::<Assets<Mesh>>().add(Sphere::new(1.0).mesh().ico(4).unwrap());
    let upper = app
        .world_mut()
        .spawn((
            SoftBody::from_mesh(mesh).with_material(material).with_cell_size(0.008).with_friction(0.6),
            Transform::from_xyz(0.0, 0.058, 0.0).with_scale(Vec3::new(0.03, 0.015, 0.025)),
        ))
        .id();
    for _ in 0..90 {
        app.update();
    }
    let resting = state(&mut app, upper).stats().soft_contacts;
    let held = lift_by_forceps(&mut app, upper, 0.01);
    let block_top = state(&mut app, lower).surface_positions().iter().map(|p| p[1]).fold(f32::MIN, f32::max);
    let low = lowest(&mut app, upper);
    let contacts = state(&mut app, upper).stats().soft_contacts;
    println!(
        "resting: {resting} soft contacts; lifted 60 mm by {held} held nodes: {:.2} mm above the block, {contacts} soft contacts",
        (low - block_top) * 1e3
    );
    assert!(resting > 0, "the body did not rest on the block");
    assert!(held > 0, "the forceps hold nothing");
    assert_eq!(contacts, 0, "nodes still touch or are held on the block");
    assert!(low - block_top > 0.02, "the body's lowest point is {} m above the block", low - block_top);
}

fn top_centre(app: &mut App, e: Entity) -> f32 {
    state(app, e)
        .surface_positions()
        .iter()
        .filter(|p| p[0].abs() < 0.006 && p[2].abs() < 0.006)
        .map(|p| p[1])
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Invariant: a frame budget picks a resolution from a step timed on a probe: a budget four
/// times larger never gives fewer cells (the timing is noisy, so only the order is asserted;
/// the expected ratio, 4x, is printed).
#[test]
fn frame_budget_picks_a_finer_body_for_a_larger_budget() {
    let mut app = app(Backend::Cpu);
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.05 };
    let small = app.world_mut().spawn(SoftBody::from_shape(shape.clone()).with_frame_budget_ms(1.0)).id();
    let large = app.world_mut().spawn(SoftBody::from_shape(shape).with_frame_budget_ms(4.0)).id();
    app.update();
    let (a, b) = (state(&mut app, small).stats().cells, state(&mut app, large).stats().cells);
    println!("1 ms -> {a} cells, 4 ms -> {b} cells (ratio {:.2})", b as f64 / a as f64);
    assert!(a >= 300 && b >= a, "{a} and {b} cells");
}

/// Invariant: a region with its own Young's modulus makes the body stiffer there: a beam fixed
/// at one end whose whole volume is a 10x region sags less after 60 steps than the uniform one.
#[test]
fn a_stiffer_region_sags_less() {
    let tip = |region: bool| {
        let mut app = app(Backend::Cpu);
        let mut body = SoftBody::from_shape(Shape::Cuboid { min: [0.0, -0.01, -0.01], max: [0.1, 0.01, 0.01] })
            .with_material(Material::new(2e4, 0.3, 1000.0).with_damping(10.0, 0.0))
            .with_cell_size(0.005)
            .fixed_in_box(Vec3::splat(-1.0), Vec3::new(0.001, 1.0, 1.0));
        if region {
            body = body.with_region(Region::Box { min: Vec3::splat(-1.0), max: Vec3::splat(1.0) }, 2e5);
        }
        let e = app.world_mut().spawn(body).id();
        for _ in 0..61 {
            app.update();
        }
        state(&mut app, e).surface_positions().iter().map(|p| p[1]).fold(f32::INFINITY, f32::min)
    };
    let (soft, stiff) = (tip(false), tip(true));
    println!("lowest point: uniform {soft:.4} m, 10x region {stiff:.4} m");
    assert!(stiff > soft + 0.001, "{stiff} vs {soft}");
}

/// Invariant: a tool cuts a body where the body is now, not where it was at rest. A soft
/// ellipsoid held at its base sags under gravity (its top drops by more than a cell); a blade
/// then moves down through it at x = 6 cm, in the world. The stroke must separate the end: the
/// blade's path is mapped into the rest shape frame by frame, and consecutive frames' strips
/// join although the body keeps moving (without the carried edge, the strips crack apart and
/// the end stays attached; with a rest-frame cut, the frames where the blade is above the sagged
/// top but below the rest top are never cut and the end stays attached too).
#[test]
fn a_sagging_body_is_cut_where_it_is_now() {
    let mut app = app(Backend::Cpu);
    let mesh = app.world_mut().resource_mut::<Assets<Mesh>>().add(Sphere::new(1.0).mesh().ico(16).unwrap());
    let body = app
        .world_mut()
        .spawn((
            SoftBody::from_mesh(mesh).with_material(Material::soft_tissue()).with_cells(3_000).fixed_below(0.004),
            Transform::from_xyz(0.0, 0.07, 0.0).with_scale(Vec3::new(0.16, 0.07, 0.11)),
        ))
        .id();
    let blade = Blade::straight([0.0, 0.0, -0.15].into(), [0.0, 0.0, 0.15].into()).unwrap();
    let tool = app.world_mut().spawn((CuttingTool::new(blade), Transform::from_xyz(0.06, 0.22, 0.0))).id();
    let mut cuts = Inbox::<BodyCut>::new();
    let mut top_before_cut = 0.0;
    for k in 1..=160u32 {
        let s = ((k.clamp(60, 150) - 60) as f32) / 90.0;
        app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.22 - 0.235 * s;
        app.update();
        cuts.poll(&app);
        if k == 60 {
            top_before_cut = state(&mut app, body).bounds().1.y;
        }
    }
    let s = state(&mut app, body);
    let h = s.cell_size() as f32;
    println!(
        "top at rest 0.140 m, sagged to {top_before_cut:.4} m before the cut (h = {:.1} mm); {} cut messages, {} pieces",
        h * 1e3,
        cuts.got.len(),
        s.stats().pieces
    );
    assert!(0.14 - top_before_cut > h, "the body should sag by more than a cell: top {top_before_cut}");
    assert!(!cuts.got.is_empty());
    assert_eq!(s.stats().pieces, 2, "the end should come off");
}

/// An app with `settings`, the fixed block ([`spawn_fixed_block`]) and a straight blade across
/// it at height `y`, after two frames: the app, the block, the tool, and an inbox of cut
/// messages read up to now.
fn block_with_blade(settings: EfgSettings, y: f32) -> (App, Entity, Entity, Inbox<BodyCut>) {
    let mut app = app_with(EfgPlugins::default().with_settings(settings));
    let body = spawn_fixed_block(&mut app);
    let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
    let tool = app.world_mut().spawn((CuttingTool::new(blade), Transform::from_xyz(0.003, y, 0.0))).id();
    app.update();
    app.update();
    let mut cuts = Inbox::<BodyCut>::new();
    cuts.poll(&app);
    cuts.got.clear();
    (app, body, tool, cuts)
}

/// Invariant: with `EfgSettings::spread_tool_motion`, a slow frame that runs several fixed steps
/// after one move of the tool spreads the blade's motion over those steps, so the body is cut a step at a time while it deforms (a
/// blade driven by hand at ~1 frame a second had swept 3.75 cm in the first step of each frame:
/// cuts made all at once left triangles across the pieces and strips stretched across the slit).
/// Here one frame of 5 fixed steps moves the blade 30 cm down through a 10 cm block: the steps
/// that sweep through the block (3 of 5, 6 cm each) each cut it, and the block comes apart
/// (the last step's share is the rest of the way). Jumped in one step (spreading off), the frame
/// makes one cut.
#[test]
fn a_slow_frame_spreads_the_blade_over_its_steps() {
    for (spread, expected) in [(false, 1), (true, 3)] {
        let settings = EfgSettings { backend: Backend::Cpu, spread_tool_motion: spread, ..default() };
        let (mut app, body, tool, mut cuts) = block_with_blade(settings, 0.2);
        // one frame of five fixed steps, the tool moved once before it
        app.insert_resource(TimeUpdateStrategy::ManualDuration(STEP * 5));
        app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = -0.1;
        app.update();
        cuts.poll(&app);
        let pieces = state(&mut app, body).stats().pieces;
        println!("spread {spread}: one frame of 5 steps: {} cut messages, {pieces} pieces", cuts.got.len());
        assert_eq!(cuts.got.len(), expected, "spread {spread}: cuts in the frame's steps");
        assert_eq!(pieces, 2, "the block should come apart");
    }
}

/// Invariant: a spread blade cuts once it has travelled half a cell since its last cut, or at
/// the frame's last step, not at every step (spread shares of 2.5 mm against 12.6 mm cells
/// had cut the stroke into 5:1 strips). One frame of 10 fixed steps moves the blade 3 cm down
/// inside a block of 1 cm cells (3 mm a step): it cuts at steps 2, 4, 6, 8 (6 mm each) and 10
/// (the frame's last), 5 cuts; cutting at every step would make 10.
#[test]
fn a_spread_blade_cuts_every_half_cell() {
    let settings = EfgSettings { backend: Backend::Cpu, spread_tool_motion: true, ..default() };
    let (mut app, _, tool, mut cuts) = block_with_blade(settings, 0.035);
    app.insert_resource(TimeUpdateStrategy::ManualDuration(STEP * 10));
    app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.005;
    app.update();
    cuts.poll(&app);
    println!("one frame of 10 steps of 3 mm: {} cut messages", cuts.got.len());
    assert_eq!(cuts.got.len(), 5, "cuts in the frame's steps");
}

/// A marker for a blade the test moves in `FixedUpdate` itself, 3 mm down each step.
#[derive(Component)]
struct MovedEachStep;

fn lower_each_step(mut q: Query<&mut Transform, With<MovedEachStep>>) {
    for mut t in &mut q {
        t.translation.y -= 0.003;
    }
}

/// Invariant: a blade whose transform moves between the fixed steps of one frame (driven in
/// `FixedUpdate`, as the examples' scripts and a rapier body stepped there are) is followed the
/// whole way every step once that is seen, so it cuts at every step where it moves through the
/// block; spread over the frame as if its transform had moved once, it would chase its target
/// (and make fewer cuts, the deferred ones then a jump at the frame's last step). One frame of
/// 10 steps, 3 mm a step inside a block of 1 cm cells: at least 9 cuts (the first step, before
/// the motion is seen, is spread).
#[test]
fn a_blade_moved_in_the_fixed_loop_is_followed_every_step() {
    let settings = EfgSettings { backend: Backend::Cpu, ..default() };
    let (mut app, _, tool, mut cuts) = block_with_blade(settings, 0.035);
    app.world_mut().entity_mut(tool).insert(MovedEachStep);
    app.add_systems(FixedUpdate, lower_each_step.before(EfgSystems::Cut));
    app.insert_resource(TimeUpdateStrategy::ManualDuration(STEP * 10));
    app.update();
    cuts.poll(&app);
    let y = app.world().get::<Transform>(tool).unwrap().translation.y;
    println!("one frame of 10 steps, the blade moved 3 mm in each: {} cut messages, at y = {y:.4}", cuts.got.len());
    assert!(cuts.got.len() >= 9, "cuts in the frame's steps: {}", cuts.got.len());
}

/// The work of gravity on the static sag, `sum m g . u`, of rapier's clamped beam at cell size
/// `h` (the functional `Resolution::AccuracyTarget` measures).
fn beam_compliance(h: f64) -> f64 {
    bevy_efg::static_compliance(common::sag_beam_model(h, Quadrature::OnePoint), [0.0, -9.81, 0.0]).unwrap()
}

/// Invariant: an accuracy target picks a resolution from the body's own convergence: a tighter
/// target (0.5%) gives more cells, and the resolution picked for 2% really is within 2% (plus 0.5% for
/// the extrapolated reference, from two finer solves at h = 25 and 17.7 mm, whose own error
/// under the same h^2 model is below 0.1%). On rapier's clamped beam.
#[test]
fn accuracy_target_picks_a_resolution_that_meets_it() {
    let mut app = app(Backend::Cpu);
    let mut cells = Vec::new();
    let mut sizes = Vec::new();
    for target in [0.02, 0.005] {
        let e = app
            .world_mut()
            .spawn(
                SoftBody::from_shape(Shape::Cuboid { min: [0.0; 3], max: [2.0, 0.2, 0.2] })
                    .with_material(Material::new(1.2e7, 0.0, 100.0))
                    .fixed_in_box(Vec3::splat(-1.0), Vec3::new(1e-6, 1.0, 1.0))
                    .with_accuracy_target(target),
            )
            .id();
        app.update();
        let s = state(&mut app, e);
        cells.push(s.stats().cells);
        sizes.push(s.cell_size());
    }
    let (a, b) = (beam_compliance(0.025), beam_compliance(0.025 / 2f64.sqrt()));
    let reference = b - (a - b) / (0.025f64.powi(2) - 0.0125f64 * 0.025) * 0.0125 * 0.025;
    let got = beam_compliance(sizes[0]);
    let err = (got / reference - 1.0).abs();
    println!(
        "targets 2% / 0.5%: h = {:.1} / {:.1} mm, {} / {} cells; realised error at 2%: {:.2}% (reference {reference:.5e} J)",
        sizes[0] * 1e3,
        sizes[1] * 1e3,
        cells[0],
        cells[1],
        err * 100.0
    );
    assert!(cells[1] > cells[0], "a tighter target should be finer: {cells:?}");
    assert!(err < 0.025, "realised error {err}");
}

/// Invariant: forceps holding a whole free body still carry its weight: with the body hanging at
/// rest from the held nodes, the internal forces sum to zero over the body, so the force on the
/// forceps (the held nodes' weight plus the tissue's pull on them) is the body's weight, M g
/// downwards. Tolerance 3%: after 3 s of damped hanging the residual motion's inertia is below
/// that (printed).
#[test]
fn forceps_carry_the_weight_of_what_they_hold() {
    let mut app = app(Backend::Cpu);
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.03, -0.03, -0.03], max: [0.03, 0.03, 0.03] })
                .with_material(Material::new(3e4, 0.3, 1000.0).with_damping(8.0, 0.0))
                .with_cell_size(0.01),
        )
        .id();
    let forceps = app.world_mut().spawn((Grasper::new(0.012), Transform::from_xyz(0.0, 0.03, 0.0))).id();
    app.update();
    app.world_mut().get_mut::<Grasper>(forceps).unwrap().closed = true;
    for _ in 0..180 {
        app.update();
    }
    let weight = state(&mut app, body).total_mass() as f32 * G;
    let g = app.world().get::<Grasper>(forceps).unwrap();
    let f = g.force.expect("the CPU backend reports the force");
    println!("forceps hold {} nodes; force {f:?} N, weight {weight:.4} N", g.held_nodes());
    assert!(g.held_nodes() > 0);
    assert!((f.y + weight).abs() < 0.03 * weight, "force {f:?} vs weight {weight}");
    assert!(f.x.abs() < 0.03 * weight && f.z.abs() < 0.03 * weight);
}

/// Whether `app` has no GPU adapter, so that a GPU test is not run (it says so); under
/// `EFG_REQUIRE_GPU=1` a missing adapter fails the test instead.
fn no_gpu(app: &App) -> bool {
    let none = app.world().resource::<EfgGpu>().context.is_none();
    if none {
        assert!(!bevy_efg::gpu::gpu_required(), "EFG_REQUIRE_GPU=1 but no adapter");
        println!("no GPU adapter: not run");
    }
    none
}

/// The highest surface point of a body within `x0..x1` near the mid-plane z = 0.
fn top_between(app: &mut App, e: Entity, x0: f32, x1: f32) -> f32 {
    state(app, e)
        .surface_positions()
        .iter()
        .filter(|p| p[0] > x0 && p[0] < x1 && p[2].abs() < 0.01)
        .map(|p| p[1])
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Forceps close on one piece: a bar (E = 300 kPa) clamped at both ends is cut through at
/// x = 0.03, then forceps 8 mm right of the kerf with a 2 cm grasp radius (reaching 12 mm into
/// the left piece) lift 2 cm. The right piece's top rises by more than 5 mm (measured 19 mm); the
/// left piece's top beside the kerf moves less than 1 mm (it is clamped and nothing holds it;
/// when the forceps took every node in their radius they held 4 of its nodes and lifted it 11 mm).
#[test]
fn forceps_close_on_one_piece_not_across_a_kerf() {
    let mut app = app(Backend::Cpu);
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.1, -0.05, -0.05], max: [0.1, 0.05, 0.05] })
                .with_material(Material::new(3e5, 0.3, 1000.0).with_damping(8.0, 0.0))
                .with_cell_size(0.0125)
                .fixed_in_box(Vec3::new(-0.2, -0.2, -0.2), Vec3::new(-0.08, 0.2, 0.2))
                .fixed_in_box(Vec3::new(0.08, -0.2, -0.2), Vec3::new(0.2, 0.2, 0.2)),
        )
        .id();
    app.update();
    let mut cuts = Inbox::<BodyCut>::new();
    let tool = blade_down_at(&mut app, 0.03, |app| cuts.poll(app));
    app.world_mut().entity_mut(tool).despawn();
    for _ in 0..30 {
        app.update();
    }
    assert_eq!(cuts.got.last().map(|c| c.pieces), Some(2), "cut through");
    let forceps = app.world_mut().spawn((Grasper::new(0.02), Transform::from_xyz(0.038, 0.05, 0.0))).id();
    app.update();
    let (left0, right0) = (top_between(&mut app, body, 0.0, 0.025), top_between(&mut app, body, 0.035, 0.06));
    app.world_mut().get_mut::<Grasper>(forceps).unwrap().closed = true;
    for k in 0..20 {
        app.world_mut().get_mut::<Transform>(forceps).unwrap().translation.y = 0.05 + 0.02 * (k as f32 + 1.0) / 20.0;
        app.update();
    }
    let held = app.world().get::<Grasper>(forceps).unwrap().held_nodes();
    let (left1, right1) = (top_between(&mut app, body, 0.0, 0.025), top_between(&mut app, body, 0.035, 0.06));
    println!("forceps hold {held} nodes; left top {left0:.4} -> {left1:.4}, right top {right0:.4} -> {right1:.4} m");
    assert!(held > 0);
    assert!(right1 - right0 > 0.005, "the held piece rose {} m", right1 - right0);
    assert!((left1 - left0).abs() < 0.001, "the piece across the kerf moved {} m", left1 - left0);
}

/// The mean over `steps` updates of `f` evaluated after each.
fn mean_over(app: &mut App, steps: usize, mut f: impl FnMut(&mut App) -> f32) -> f32 {
    let mut sum = 0.0;
    for _ in 0..steps {
        app.update();
        sum += f(app);
    }
    sum / steps as f32
}

/// The vertices of piece `e` (a body's or fragment's own mesh) as they are drawn now.
fn piece_vertices(app: &App, e: Entity) -> Vec<Vec3> {
    let h = &app.world().get::<Mesh3d>(e).expect("a mesh").0;
    let m = app.world().resource::<Assets<Mesh>>().get(h).unwrap();
    let Some(VertexAttributeValues::Float32x3(p)) = m.attribute(Mesh::ATTRIBUTE_POSITION) else { panic!() };
    let Some(Indices::U32(i)) = m.indices() else { panic!("u32 indices") };
    let used: std::collections::BTreeSet<u32> = i.iter().copied().collect();
    used.iter().map(|&v| Vec3::from(p[v as usize])).collect()
}

/// Invariant: the top 2 cm of a block (its base clamped) cut off by a horizontal blade rest on
/// the block: the piece is a fragment of the same body, touching its parent across the cut.
/// Without soft contact it would fall through (free fall: 0.3 m in the 0.25 s after the cut).
/// Tolerances: the fragment's lowest vertex stays above the block's top beneath it less one
/// step's fall (g dt^2 = 2.7 mm) and 1 mm of the faces' deformation; the force between the two
/// pieces, averaged over the last 30 of 120 steps, is the fragment's weight within 10% (it
/// still rings slightly: Rayleigh damping only).
#[test]
fn a_piece_cut_off_the_top_rests_on_its_block() {
    piece_on_its_block(Backend::Cpu);
}

/// The same on the GPU backend (the holds' forces from the step's one readback, the load on the
/// block uploaded as its external nodal forces).
#[test]
fn a_piece_cut_off_the_top_rests_on_its_block_on_the_gpu() {
    if no_gpu(&app(Backend::Gpu)) {
        return;
    }
    piece_on_its_block(Backend::Gpu);
}

fn piece_on_its_block(backend: Backend) {
    let (mut app, body, frag, mass) = piece_settled_on_its_block(backend);
    let force = mean_over(&mut app, 30, |app| app.world().resource::<EfgSoftContacts>().force_on(frag).y);
    let top = piece_vertices(&app, frag);
    let base = piece_vertices(&app, body);
    // the block's top under the fragment's lowest vertex
    let low = top.iter().copied().min_by(|a, b| a.y.total_cmp(&b.y)).unwrap();
    let under = base
        .iter()
        .filter(|p| (p.x - low.x).abs() < 0.01 && (p.z - low.z).abs() < 0.01)
        .map(|p| p.y)
        .fold(f32::NEG_INFINITY, f32::max);
    let pairs = app.world().resource::<EfgSoftContacts>().pairs.clone();
    println!(
        "{backend:?}: fragment {mass:.4} kg: lowest vertex {:.2} mm, block top beneath {:.2} mm; force from the block {force:.4} N \
         against weight {:.4} N; pairs {pairs:?}",
        low.y * 1e3,
        under * 1e3,
        mass * G
    );
    assert!(low.y > under - 0.0027 - 0.001, "the fragment sank {} m into the block", under - low.y);
    assert!(low.y > 0.03, "the fragment fell to {} m", low.y);
    assert!((force - mass * G).abs() < 0.1 * mass * G, "the block carries {force} N of {} N", mass * G);
}

/// Invariant: a piece resting on its block stays held there through the cutting frames of a
/// stroke elsewhere on the block (a notch into the block's side, 1 cm below the face the piece
/// lies on): in every cutting frame the block carries the piece's weight within 25% and the
/// piece sinks no more than 1 mm. (25%: the settled piece still rings by a few per cent, and
/// the notch's frames re-map the block's surface near it.)
///
/// Each cutting frame renumbers the block's surface; the holds on it follow their triangle's
/// corners through the renumbering, and the block keeps its nodal load through the frame.
/// Before, every cutting frame released every hold on the block: the force fell to nothing
/// for the frame (0.005-0.013 N) and the piece dropped out of its holds, frame after frame.
#[test]
fn a_piece_on_its_block_stays_held_through_a_cut_elsewhere() {
    held_through_a_cut_elsewhere(Backend::Cpu);
}

/// The same on the GPU backend.
#[test]
fn a_piece_on_its_block_stays_held_through_a_cut_elsewhere_on_the_gpu() {
    if no_gpu(&app(Backend::Gpu)) {
        return;
    }
    held_through_a_cut_elsewhere(Backend::Gpu);
}

fn held_through_a_cut_elsewhere(backend: Backend) {
    let (mut app, _body, frag, mass) = piece_settled_on_its_block(backend);
    let weight = mass * G;
    let low = |app: &App| piece_vertices(app, frag).iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
    let before = low(&app);
    // a vertical blade (y from 0.01 to 0.03 m) at x = -0.03 m, pushed in along z to z = -0.02 m
    let blade = Blade::straight([0.0, -0.01, 0.0].into(), [0.0, 0.01, 0.0].into()).unwrap();
    let tool = app
        .world_mut()
        .spawn((CuttingTool::new(blade), RigidBody::KinematicPositionBased, Transform::from_xyz(-0.03, 0.02, -0.1)))
        .id();
    let mut cuts = Inbox::<BodyCut>::new();
    let mut during = Vec::new();
    for k in 0..12 {
        app.world_mut().get_mut::<Transform>(tool).unwrap().translation.z = -0.1 + 0.08 * (k as f32 + 1.0) / 12.0;
        let seen = cuts.got.len();
        app.update();
        cuts.poll(&app);
        if cuts.got.len() > seen {
            during.push((app.world().resource::<EfgSoftContacts>().force_on(frag).y, low(&app)));
        }
    }
    println!(
        "{backend:?}: a notch in {} cutting frames: (force from the block, lowest vertex) {during:?}; weight {weight:.4} N, lowest before {before:.4} m",
        during.len()
    );
    assert!(during.len() >= 3, "the notch cut in {} frames", during.len());
    assert!(cuts.got.iter().all(|c| c.pieces <= 2), "the notch severs nothing: {:?}", cuts.got);
    for (k, &(f, y)) in during.iter().enumerate() {
        assert!((f - weight).abs() < 0.25 * weight, "cutting frame {k}: the block carries {f} N of {weight} N");
        assert!(y > before - 0.001, "cutting frame {k}: the piece sank to {y} m from {before} m");
    }
}

fn piece_settled_on_its_block(backend: Backend) -> (App, Entity, Entity, f32) {
    let mut app = soft_contact_app_on(backend, Vec3::new(0.0, -G, 0.0));
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.05, 0.0, -0.05], max: [0.05, 0.06, 0.05] })
                .with_material(Material::new(3e4, 0.3, 1000.0).with_damping(8.0, 0.0))
                .with_cell_size(0.0125)
                .fixed_below(0.005),
        )
        .id();
    app.update();
    // a blade along x at y = 0.04, swept along z through the block
    let blade = Blade::straight([-0.1, 0.0, 0.0].into(), [0.1, 0.0, 0.0].into()).unwrap();
    let tool = app
        .world_mut()
        .spawn((CuttingTool::new(blade), RigidBody::KinematicPositionBased, Transform::from_xyz(0.0, 0.04, -0.1)))
        .id();
    let mut seps = Inbox::<FragmentSeparated>::new();
    for k in 0..30 {
        app.world_mut().get_mut::<Transform>(tool).unwrap().translation.z = -0.1 + 0.2 * (k as f32 + 1.0) / 30.0;
        app.update();
        seps.poll(&app);
    }
    app.world_mut().entity_mut(tool).despawn();
    assert_eq!(seps.got.len(), 1, "one piece came off: {:?}", seps.got);
    let (frag, mass) = (seps.got[0].fragment, seps.got[0].mass as f32);
    for _ in 0..90 {
        app.update();
    }
    (app, body, frag, mass)
}

/// Invariant: two soft blocks stacked on a fixed rapier table come to rest: the table carries
/// both weights and the lower block the upper one's, each within 10% (averaged over the last 30
/// of 180 steps; the stack still rings slightly), and the upper block never sinks into the lower
/// one by more than one step's fall plus 1 mm. Before the upper block's resting nodes were held
/// on the lower one through the step (the projection after the step alone), it sank through.
#[test]
fn two_soft_blocks_stack_on_a_rapier_table() {
    stack_two_blocks(Backend::Cpu);
}

/// The same on the GPU backend (held nodes' forces measured on the CPU from the step's readback,
/// the load on the lower block uploaded as its external nodal forces).
#[test]
fn two_soft_blocks_stack_on_a_rapier_table_on_the_gpu() {
    if no_gpu(&app(Backend::Gpu)) {
        return;
    }
    stack_two_blocks(Backend::Gpu);
}

/// A fixed rapier table (top at y = 0) and on it, 1 mm above, a 10 x 4 x 10 cm soft block at 1 cm
/// cells: the table's and the block's entities and the block's material.
fn soft_block_on_table(app: &mut App) -> (Entity, Entity, Material) {
    let table = app
        .world_mut()
        .spawn((Collider::cuboid(0.5, 0.05, 0.5), Transform::from_xyz(0.0, -0.05, 0.0), RigidBody::Fixed))
        .id();
    let material = Material::new(3e4, 0.3, 1000.0).with_damping(8.0, 0.0);
    let block = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.05, 0.001, -0.05], max: [0.05, 0.041, 0.05] })
                .with_material(material)
                .with_cell_size(0.01),
        )
        .id();
    (table, block, material)
}

/// Soft contact on, the block on the table ([`soft_block_on_table`]) and above it a 6 x 3 x 6
/// cm block of the same material whose bottom is at `bottom` (the lower block's top is at
/// 0.041 m): the app, the table, the lower and the upper block.
fn two_blocks(backend: Backend, bottom: f64) -> (App, Entity, Entity, Entity) {
    let mut settings = EfgSettings { backend, allow_software_gpu: true, gravity: Vec3::new(0.0, -G, 0.0), ..default() };
    settings.soft_contact.enabled = true;
    let mut app = app_with(EfgPlugins::default().with_settings(settings));
    let (table, lower, material) = soft_block_on_table(&mut app);
    let upper = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [-0.03, bottom, -0.03], max: [0.03, bottom + 0.03, 0.03] })
                .with_material(material)
                .with_cell_size(0.01),
        )
        .id();
    (app, table, lower, upper)
}

/// Runs `frames` frames; the most the lower block's top rose above the upper block's bottom (m).
fn deepest_overlap(app: &mut App, lower: Entity, upper: Entity, frames: usize) -> f32 {
    let mut worst = f32::NEG_INFINITY;
    for _ in 0..frames {
        app.update();
        let top = state(app, lower).surface_positions().iter().map(|p| p[1]).fold(f32::MIN, f32::max);
        let bottom = state(app, upper).surface_positions().iter().map(|p| p[1]).fold(f32::MAX, f32::min);
        worst = worst.max(top - bottom);
    }
    worst
}

fn stack_two_blocks(backend: Backend) {
    let (mut app, table, lower, upper) = two_blocks(backend, 0.046);
    app.update();
    let (m_low, m_up) = (state(&mut app, lower).total_mass() as f32, state(&mut app, upper).total_mass() as f32);
    let worst = deepest_overlap(&mut app, lower, upper, 150);
    let (mut on_table, mut on_lower) = (0.0, 0.0);
    let mut ms: Vec<(f64, f64)> = Vec::new();
    for _ in 0..30 {
        app.update();
        on_table += app.world().get::<ContactForce>(table).map(|f| -f.force.y).unwrap_or(0.0) / 30.0;
        on_lower += -app.world().resource::<EfgSoftContacts>().force_on(lower).y / 30.0;
        let f = app.world().resource::<EfgFrameStats>();
        ms.push((f.soft_contact_ms, f.step_ms));
    }
    // what soft contact costs in the frame (a figure to read, not asserted: shared machines)
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (soft, step) = (median(ms.iter().map(|m| m.0).collect()), median(ms.iter().map(|m| m.1).collect()));
    println!(
        "{backend:?}: table carries {on_table:.3} N of {:.3} N; the lower block {on_lower:.3} N of {:.3} N; deepest \
         overlap {:.2} mm; median soft contact {soft:.2} ms, steps {step:.2} ms",
        (m_low + m_up) * G,
        m_up * G,
        worst * 1e3
    );
    assert!((on_table - (m_low + m_up) * G).abs() < 0.1 * (m_low + m_up) * G, "table {on_table} N");
    assert!((on_lower - m_up * G).abs() < 0.1 * m_up * G, "lower block {on_lower} N");
    assert!(worst < 0.0027 + 0.001, "the upper block sank {worst} m into the lower");
}

/// A 6 x 3 x 6 cm soft block dropped from `height` above a 4 cm soft block on a table (1 cm
/// cells, soft contact on), 60 steps: the deepest overlap of the two surfaces and the blocks'
/// mean heights at the end.
fn drop_block(height: f64) -> (f32, f32, f32) {
    let (mut app, _, lower, upper) = two_blocks(Backend::Cpu, 0.041 + height);
    app.update();
    let worst = deepest_overlap(&mut app, lower, upper, 60);
    let mean = |app: &mut App, e| {
        let p = state(app, e).surface_positions();
        p.iter().map(|p| p[1]).sum::<f32>() / p.len() as f32
    };
    let (y_up, y_low) = (mean(&mut app, upper), mean(&mut app, lower));
    println!("dropped {height} m: deepest overlap {:.2} mm; mean heights {y_up:.4} over {y_low:.4} m", worst * 1e3);
    (worst, y_up, y_low)
}

/// Invariant: a soft block dropped 5 cm onto another stops on it: it meets it at ~1 m/s, 16.5 mm
/// a 60 Hz step against 1 cm cells (more than the band a vertex may sink and be caught). Bound:
/// the deepest overlap stays under 5 mm (measured 1.6 mm; passing through is 4 cm and more),
/// and the dropped block ends on top.
#[test]
fn a_soft_block_dropped_onto_another_stops_on_it() {
    let (worst, y_up, y_low) = drop_block(0.05);
    assert!(worst < 0.005, "the dropped block sank {worst} m into the lower one");
    assert!(y_up > y_low + 0.02, "the dropped block should end on top: {y_up} against {y_low}");
}

/// The same from 7 cm (1.2 m/s, 19.5 mm a step) passes through (overlap ~40 mm, the dropped
/// block ends below), with the capture radius's motion term or without it: not fixed (#15).
#[test]
#[ignore = "a soft block meeting another at 19.5 mm a step (1 cm cells) passes through it (#15)"]
fn a_soft_block_dropped_faster_onto_another_stops_on_it() {
    let (worst, y_up, y_low) = drop_block(0.07);
    assert!(worst < 0.005, "the dropped block sank {worst} m into the lower one");
    assert!(y_up > y_low + 0.02, "the dropped block should end on top: {y_up} against {y_low}");
}

/// A strip clamped at its left end, its right end taken by forceps and carried up, back over
/// the strip and down onto it, the held end 6 mm above the strip's top (the strip is 1 cm
/// thick, so its end's underside is pressed 4 mm into the strip). Returns how deep the folded
/// end's vertices lie below the strip's top beneath them at the end (m).
fn fold_strip(self_contact: bool) -> f32 {
    let mut app = soft_contact_app(Vec3::new(0.0, -G, 0.0));
    let body = app
        .world_mut()
        .spawn(
            SoftBody::from_shape(Shape::Cuboid { min: [0.0, 0.0, -0.02], max: [0.16, 0.01, 0.02] })
                .with_material(Material::new(1e5, 0.3, 1000.0).with_damping(8.0, 0.0))
                .with_cell_size(0.005)
                .with_self_contact(self_contact)
                .fixed_in_box(Vec3::new(-0.1, -0.1, -0.1), Vec3::new(0.03, 0.1, 0.1)),
        )
        .id();
    let forceps = app.world_mut().spawn((Grasper::new(0.008), Transform::from_xyz(0.155, 0.01, 0.0))).id();
    app.update();
    app.world_mut().get_mut::<Grasper>(forceps).unwrap().closed = true;
    let path = |s: f32| -> Vec3 {
        // up 6 cm, back 9 cm, down to 6 mm above the strip's top
        if s < 1.0 {
            Vec3::new(0.155, 0.01 + 0.06 * s, 0.0)
        } else if s < 2.0 {
            Vec3::new(0.155 - 0.09 * (s - 1.0), 0.07, 0.0)
        } else {
            Vec3::new(0.065, 0.07 - 0.054 * (s - 2.0).min(1.0), 0.0)
        }
    };
    for k in 0..240 {
        app.world_mut().get_mut::<Transform>(forceps).unwrap().translation = path(k as f32 / 60.0);
        app.update();
    }
    let held = app.world().get::<Grasper>(forceps).unwrap().held_nodes();
    let st = state(&mut app, body);
    let rest = st.surface_positions().to_vec();
    let mut st_rest = Vec::new();
    // rest positions (body frame = world at spawn)
    let mut app_ref = app;
    st_rest.extend(app_ref.world_mut().get_mut::<EfgBodyState>(body).unwrap().rest_surface_positions().iter().copied());
    // the strip's top under the fold: rest top-face vertices between x = 3.5 and 10 cm
    let strip: Vec<Vec3> = rest
        .iter()
        .zip(&st_rest)
        .filter(|(_, r)| r[1] > 0.0099 && r[0] > 0.035 && r[0] < 0.10)
        .map(|(p, _)| Vec3::from(*p))
        .collect();
    // the folded end: vertices whose rest x is beyond 13 cm
    let mut deepest = f32::NEG_INFINITY;
    for (p, r) in rest.iter().zip(&st_rest) {
        if r[0] < 0.13 {
            continue;
        }
        let p = Vec3::from(*p);
        let top = strip
            .iter()
            .filter(|q| (q.x - p.x).abs() < 0.004 && (q.z - p.z).abs() < 0.004)
            .map(|q| q.y)
            .fold(f32::NEG_INFINITY, f32::max);
        if top.is_finite() {
            deepest = deepest.max(top - p.y);
        }
    }
    println!(
        "self contact {self_contact}: forceps hold {held} nodes; the folded end lies {:.2} mm below the strip's top",
        deepest * 1e3
    );
    assert!(held > 0);
    deepest
}

/// Invariant: a strip folded back onto itself by forceps does not pass through itself with self
/// contact on: its pressed end stays above the strip's top beneath it within 1.5 mm (the
/// strip's top is sampled at its vertices, 5 mm apart, so a bent face lies up to ~1 mm between
/// them); with self contact off the same fold sinks the end more than 3 mm in (the control: the
/// test can fail).
#[test]
#[ignore = "open (#15): the fold never reaches the strip (its control fails: the end stays 37 mm above): the forceps translate without turning, so the held end keeps pointing along +x and the strip makes an S, its tip vertices blends of held and free nodes 24 mm apart; turned forceps on a soft 5 mm strip gave thousands of false self contacts (see the issue note); run with --ignored"]
fn a_strip_folded_onto_itself_does_not_pass_through_itself() {
    let with = fold_strip(true);
    let without = fold_strip(false);
    assert!(without > 0.003, "the control did not press the end in: {without} m");
    assert!(with < 0.0015, "the folded end sank {with} m into the strip");
}

/// An app on the CPU with contact between soft bodies turned on (it is off by default) and the
/// given gravity.
fn soft_contact_app(gravity: Vec3) -> App {
    soft_contact_app_on(Backend::Cpu, gravity)
}

/// The same on the given backend (a software GPU allowed).
fn soft_contact_app_on(backend: Backend, gravity: Vec3) -> App {
    let mut settings = EfgSettings { backend, allow_software_gpu: true, gravity, ..Default::default() };
    settings.soft_contact.enabled = true;
    app_with(EfgPlugins::default().with_settings(settings))
}

/// Invariant: two soft blocks spawned overlapping by 3 mm, without gravity, are pushed apart by
/// the contact between them through the plugin's path (detection on the stepped surfaces, one
/// state read per body, corrections, the pair's force reported): after 30 steps the overlap is
/// under 0.5 mm (a tenth of a cell: the faces' own bending), one pair was reported whose force
/// (summed over the steps) pushed the blocks apart, and the blocks' mean position along x moved by less than
/// 0.1 mm (the exchange is exact: what one block gains the other loses; equal masses).
#[test]
fn overlapping_soft_blocks_are_pushed_apart_by_the_plugin() {
    let mut app = soft_contact_app(Vec3::ZERO);
    let material = Material::new(3e4, 0.3, 1000.0).with_damping(8.0, 0.0);
    let spawn = |app: &mut App, x0: f32| {
        app.world_mut()
            .spawn(
                SoftBody::from_shape(Shape::Cuboid { min: [x0 as f64, 0.0, 0.0], max: [x0 as f64 + 0.04, 0.04, 0.04] })
                    .with_material(material)
                    .with_cell_size(0.01),
            )
            .id()
    };
    let (a, b) = (spawn(&mut app, 0.0), spawn(&mut app, 0.037));
    app.update();
    let mean_x = |app: &mut App| {
        let xs = |app: &mut App, e| {
            let p = state(app, e).surface_positions();
            p.iter().map(|p| p[0]).sum::<f32>() / p.len() as f32
        };
        (xs(app, a) + xs(app, b)) * 0.5
    };
    let overlap = |app: &mut App| {
        let right_of_a = state(app, a).surface_positions().iter().map(|p| p[0]).fold(f32::MIN, f32::max);
        let left_of_b = state(app, b).surface_positions().iter().map(|p| p[0]).fold(f32::MAX, f32::min);
        right_of_a - left_of_b
    };
    // spawned 3 mm into each other, their mean position at x = 38.5 mm; the first update built
    // them, stepped once and resolved the contact
    let (x0, o0) = (0.0385, 0.003);
    let mut pairs = app.world().resource::<EfgSoftContacts>().pairs.clone();
    let first = overlap(&mut app);
    // the force on the left block, summed over the steps (the first step only moves positions)
    let mut push_on_a = 0.0;
    for _ in 0..30 {
        app.update();
        let now = &app.world().resource::<EfgSoftContacts>().pairs;
        for p in now {
            push_on_a += if p.a == a { p.force_on_a.x } else { -p.force_on_a.x };
        }
        if pairs.is_empty() {
            pairs = now.clone();
        }
    }
    let (x1, o1) = (mean_x(&mut app), overlap(&mut app));
    println!(
        "overlap {:.2} -> {:.2} (first step) -> {:.2} mm; mean x {:.3} -> {:.3} mm; first pairs {pairs:?}",
        o0 * 1e3,
        first * 1e3,
        o1 * 1e3,
        x0 * 1e3,
        x1 * 1e3
    );
    assert!(o1 < 0.0005, "still overlapping by {o1} m");
    assert_eq!(pairs.len(), 1, "{pairs:?}");
    assert!(push_on_a < 0.0, "the force on the left block points left: {push_on_a} N summed");
    assert!((x1 - x0).abs() < 1e-4, "the pair's mean position moved {} m", x1 - x0);
}
