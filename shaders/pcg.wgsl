// The implicit step's PCG loop on the GPU, after the point pass of kp_points.wgsl. All node
// vectors live in one buffer `state` (vector k of node i, axis a at (k * n + i) * 3 + a); the
// scalars of the solve (rho, curvature, alpha, beta, residual norms, a convergence latch) and
// the dot products' partial sums live in `scalars`. Mirrors `step_inner` and `pcg` in
// src/solver/mod.rs. Nothing is read back inside the loop.

struct Params {
    n: u32,            // nodes
    node_cap: u32,     // inverse adjacency row capacity
    src: u32,          // vector the gather's mass term reads (A p: P, A x: X)
    dst: u32,          // vector the gather writes
    mode: u32,         // gather: 0 = A src, 1 = raw force
    va: u32,           // dot: first vector
    vb: u32,           // dot: second vector
    slot: u32,         // dot: scalar slot written
    dt: f32,
    cm: f32,           // 1 + dt alpha_m
    ck: f32,           // dt^2 + dt beta_k
    lead: f32,         // ck / dt
    alpha_m: f32,
    tol2: f32,         // relative tolerance squared
    gx: f32,
    gy: f32,
    gz: f32,
    curv_tol: f32,     // the paper's threshold 2: stop when p^T A p <= curv_tol * (first p^T A p)
    _pad1: f32,
    _pad2: f32,
}

const U: u32 = 0u;
const V: u32 = 1u;
const X: u32 = 2u;
const R: u32 = 3u;
const Z: u32 = 4u;
const P: u32 = 5u;
const AP: u32 = 6u;
const B: u32 = 7u;
const TMP: u32 = 8u;
const EXT: u32 = 9u;
const PRESC: u32 = 10u;
const KD: u32 = 11u;
const DINV: u32 = 12u;
const F: u32 = 13u;
const MASS: u32 = 14u;   // (m, m, m)
const FIXED: u32 = 15u;  // (1, 1, 1) where fixed
const MGC: u32 = 16u;    // the multigrid's coarse correction before rotation (corotational)

// scalars
const S_RHO: u32 = 0u;
const S_D: u32 = 1u;
const S_ALPHA: u32 = 2u;
const S_BETA: u32 = 3u;
const S_RHO_NEW: u32 = 4u;
const S_RR: u32 = 5u;
const S_BB: u32 = 6u;
const S_DONE: u32 = 7u;
const S_ITERS: u32 = 8u;
const S_BREAK: u32 = 9u;
const S_FAIL_D: u32 = 10u;
const S_D0: u32 = 11u;
const S_OMEGA: u32 = 12u;   // the multigrid's fine smoothing weight (written by the CPU set-up)
const S_PARTIAL: u32 = 16u;

const CHUNK: u32 = 256u;
// Squared residuals below this are round-off of underflow, not residuals (as on the CPU:
// f32 MIN_POSITIVE / EPSILON); GPUs flush subnormals, so p^T A p would read 0 past it.
const TINY: f32 = 1e-31;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> node_slots: array<u32>;
@group(0) @binding(2) var<storage, read> node_lens: array<u32>;
@group(0) @binding(3) var<storage, read> slots: array<f32>;
@group(0) @binding(4) var<storage, read_write> state: array<f32>;
@group(0) @binding(5) var<storage, read_write> scalars: array<f32>;
// per point: its corotational frame R, row-major (kp_points.wgsl writes it)
@group(0) @binding(6) var<storage, read> rot: array<f32>;
// per node: the point whose frame rotates the multigrid's coarse correction
@group(0) @binding(7) var<storage, read> node_point: array<u32>;

fn at(k: u32, i: u32) -> u32 {
    return (k * params.n + i) * 3u;
}

fn vget(k: u32, i: u32) -> vec3<f32> {
    let o = at(k, i);
    return vec3<f32>(state[o], state[o + 1u], state[o + 2u]);
}

fn vput(k: u32, i: u32, v: vec3<f32>) {
    let o = at(k, i);
    state[o] = v.x;
    state[o + 1u] = v.y;
    state[o + 2u] = v.z;
}

fn is_fixed(i: u32) -> bool {
    return state[at(FIXED, i)] != 0.0;
}

@compute @workgroup_size(64)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    var acc = vec3<f32>(0.0);
    let base = i * params.node_cap;
    for (var s = 0u; s < node_lens[i]; s++) {
        let f = node_slots[base + s];
        acc += vec3<f32>(slots[3u * f], slots[3u * f + 1u], slots[3u * f + 2u]);
    }
    if (params.mode == 1u) {
        vput(params.dst, i, acc);
    } else if (is_fixed(i)) {
        vput(params.dst, i, vec3<f32>(0.0));
    } else {
        let m = params.cm * state[at(MASS, i)];
        vput(params.dst, i, m * vget(params.src, i) - params.ck * acc);
    }
}

@compute @workgroup_size(64)
fn prepare(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(TMP, i, vget(U, i) + params.lead * vget(V, i));
}

@compute @workgroup_size(64)
fn rhs(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    let m = state[at(MASS, i)];
    if (is_fixed(i)) {
        vput(X, i, (vget(PRESC, i) - vget(U, i)) * (1.0 / params.dt) - vget(V, i));
        vput(B, i, vec3<f32>(0.0));
    } else {
        let g = vec3<f32>(params.gx, params.gy, params.gz);
        vput(B, i, params.dt * (vget(F, i) + vget(EXT, i) + m * g - params.alpha_m * m * vget(V, i)));
        vput(X, i, vec3<f32>(0.0));
    }
}

// The Jacobi preconditioner: DINV = 1 / (cm m + ck diag K), zero at fixed nodes.
@compute @workgroup_size(64)
fn dinv(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    if (is_fixed(i)) {
        vput(DINV, i, vec3<f32>(0.0));
    } else {
        vput(DINV, i, vec3<f32>(1.0) / (params.cm * state[at(MASS, i)] + params.ck * vget(KD, i)));
    }
}

@compute @workgroup_size(64)
fn init_r(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    var r = vget(B, i) - vget(AP, i);
    if (is_fixed(i)) {
        r = vec3<f32>(0.0);
    }
    let z = vget(DINV, i) * r;
    vput(R, i, r);
    vput(Z, i, z);
    vput(P, i, z);
}

// Dot product, stage 1: one invocation per chunk of CHUNK nodes, summed in order.
@compute @workgroup_size(64)
fn dot_partial(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let start = c * CHUNK;
    if (start >= params.n) {
        return;
    }
    let end = min(start + CHUNK, params.n);
    var s = 0.0;
    for (var i = start; i < end; i++) {
        s += dot(vget(params.va, i), vget(params.vb, i));
    }
    scalars[S_PARTIAL + c] = s;
}

// Dot product, stage 2: the partials in order, into scalars[slot].
@compute @workgroup_size(1)
fn dot_final() {
    let chunks = (params.n + CHUNK - 1u) / CHUNK;
    var s = 0.0;
    for (var c = 0u; c < chunks; c++) {
        s += scalars[S_PARTIAL + c];
    }
    scalars[params.slot] = s;
}

// |b|^2 for the relative test; 1 when b = 0 (motion driven only by prescribed nodes), which makes
// the test absolute, as on the CPU.
fn reference() -> f32 {
    return select(scalars[S_BB], 1.0, scalars[S_BB] == 0.0);
}

// After the first rho and rr: the latch starts open unless the residual is already small.
@compute @workgroup_size(1)
fn start() {
    scalars[S_RHO] = scalars[S_RHO_NEW];
    scalars[S_ITERS] = 0.0;
    scalars[S_BREAK] = 0.0;
    scalars[S_D0] = -1.0;
    scalars[S_DONE] = select(0.0, 1.0, scalars[S_RR] <= params.tol2 * reference() || scalars[S_RR] <= TINY);
}

@compute @workgroup_size(1)
fn alpha() {
    let d = scalars[S_D];
    if (scalars[S_DONE] != 0.0) {
        scalars[S_ALPHA] = 0.0;
    } else if (!(d > 0.0) && scalars[S_RR] <= 1e6 * TINY) {
        // The residual is at the edge of underflow: converged, nothing meaningful left.
        scalars[S_ALPHA] = 0.0;
        scalars[S_DONE] = 1.0;
    } else if (!(d > 0.0)) {
        // p^T A p <= 0: A is not positive definite. Stop, never divide by it.
        scalars[S_ALPHA] = 0.0;
        scalars[S_BREAK] = 1.0;
        scalars[S_FAIL_D] = d;
        scalars[S_DONE] = 1.0;
    } else {
        scalars[S_ALPHA] = scalars[S_RHO] / d;
        scalars[S_ITERS] += 1.0;
        if (scalars[S_D0] < 0.0) {
            scalars[S_D0] = d;
        }
    }
}

@compute @workgroup_size(64)
fn update_xr(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    let a = scalars[S_ALPHA];
    vput(X, i, vget(X, i) + a * vget(P, i));
    let r = vget(R, i) - a * vget(AP, i);
    vput(R, i, r);
    vput(Z, i, vget(DINV, i) * r);
}

@compute @workgroup_size(1)
fn beta() {
    let rho = scalars[S_RHO];
    scalars[S_BETA] = select(0.0, scalars[S_RHO_NEW] / rho, rho != 0.0);
    scalars[S_RHO] = scalars[S_RHO_NEW];
    if (scalars[S_RR] <= params.tol2 * reference() || scalars[S_RR] <= TINY || scalars[S_RHO] == 0.0) {
        scalars[S_DONE] = 1.0;
    }
    if (params.curv_tol > 0.0 && scalars[S_DONE] == 0.0 && scalars[S_D] <= params.curv_tol * scalars[S_D0]) {
        scalars[S_DONE] = 1.0;
    }
}

@compute @workgroup_size(64)
fn update_p(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(P, i, vget(Z, i) + scalars[S_BETA] * vget(P, i));
}

@compute @workgroup_size(64)
fn finish(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    let v = vget(V, i) + vget(X, i);
    vput(V, i, v);
    if (is_fixed(i)) {
        vput(U, i, vget(PRESC, i));
    } else {
        vput(U, i, vget(U, i) + params.dt * v);
    }
}

// The multigrid V-cycle's fine level (z = B r with r in R, z in Z; AP and TMP are its scratch,
// free between the CG's uses of them). The coarse levels are in multigrid.wgsl and transfer.wgsl.

// The first damped-Jacobi sweep from zero: Z = omega DINV R.
@compute @workgroup_size(64)
fn mg_smooth_first(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(Z, i, scalars[S_OMEGA] * vget(DINV, i) * vget(R, i));
}

// A damped-Jacobi sweep after AP = A Z: Z += omega DINV (R - AP).
@compute @workgroup_size(64)
fn mg_smooth(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(Z, i, vget(Z, i) + scalars[S_OMEGA] * vget(DINV, i) * (vget(R, i) - vget(AP, i)));
}

// The residual restricted to the coarse levels: TMP = R - AP, zero at fixed nodes.
@compute @workgroup_size(64)
fn mg_residual(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    if (is_fixed(i)) {
        vput(TMP, i, vec3<f32>(0.0));
    } else {
        vput(TMP, i, vget(R, i) - vget(AP, i));
    }
}

// After the first V-cycle: P = Z.
@compute @workgroup_size(64)
fn copy_zp(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(P, i, vget(Z, i));
}

// Corotational: the node's frame (that of its nearest point), row-major.
fn node_rot(i: u32) -> mat3x3<f32> {
    let o = 9u * node_point[i];
    // WGSL matrices are column-major: columns of R are its rows' transposes
    return transpose(mat3x3<f32>(
        vec3<f32>(rot[o], rot[o + 1u], rot[o + 2u]),
        vec3<f32>(rot[o + 3u], rot[o + 4u], rot[o + 5u]),
        vec3<f32>(rot[o + 6u], rot[o + 7u], rot[o + 8u]),
    ));
}

// Corotational: the restricted residual in the node's unrotated frame, TMP = R^T TMP.
@compute @workgroup_size(64)
fn mg_rotate_in(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(TMP, i, transpose(node_rot(i)) * vget(TMP, i));
}

@compute @workgroup_size(64)
fn mg_zero_c(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(MGC, i, vec3<f32>(0.0));
}

// Corotational: the prolonged correction rotated back and added, Z += R MGC.
@compute @workgroup_size(64)
fn mg_rotate_out(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    vput(Z, i, vget(Z, i) + node_rot(i) * vget(MGC, i));
}
