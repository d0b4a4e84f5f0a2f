// The multigrid V-cycle's coarse levels on the GPU (the fine level's smoothing is in pcg.wgsl).
// Mirrors `jacobi`, `residual`, `restrict`, `prolong_add` and the direct solve in
// src/solver/multigrid.rs. A level's node vectors live in one buffer `state` (vector k of node
// i, axis a at (k * n + i) * 3 + a), like the fine level's in pcg.wgsl. The transfers are
// gathers over padded rows (restriction: per coarse node, its finer nodes; prolongation: per
// finer node, its coarse nodes), so no float atomics are needed.

// Level vectors.
const B: u32 = 0u;
const X: u32 = 1u;
const AX: u32 = 2u;
const T: u32 = 3u;
const DINV: u32 = 4u;
const KD: u32 = 5u;
const MASS: u32 = 6u;   // (m, m, m)
const FIXED: u32 = 7u;  // (1, 1, 1) where held

struct LevelParams {
    n: u32,
    node_cap: u32,
    _a: u32,
    _b: u32,
    cm: f32,
    ck: f32,
    omega: f32,
    _c: f32,
}

@group(0) @binding(0) var<uniform> lp: LevelParams;
@group(0) @binding(1) var<storage, read> node_slots: array<u32>;
@group(0) @binding(2) var<storage, read> node_lens: array<u32>;
@group(0) @binding(3) var<storage, read> slots: array<f32>;
@group(0) @binding(4) var<storage, read_write> state: array<f32>;

fn at(k: u32, i: u32) -> u32 {
    return (k * lp.n + i) * 3u;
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

fn held(i: u32) -> bool {
    return state[at(FIXED, i)] != 0.0;
}

// DINV = 1 / (cm m + ck diag K), zero where held (`set_preconditioner`).
@compute @workgroup_size(64)
fn level_dinv(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= lp.n) {
        return;
    }
    if (held(i)) {
        vput(DINV, i, vec3<f32>(0.0));
    } else {
        vput(DINV, i, vec3<f32>(1.0) / (lp.cm * state[at(MASS, i)] + lp.ck * vget(KD, i)));
    }
}

// AX = cm M X - ck (K X), zero where held; K X gathered from the point pass's slot forces
// (`Operator::apply`).
@compute @workgroup_size(64)
fn level_ax(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= lp.n) {
        return;
    }
    var acc = vec3<f32>(0.0);
    let base = i * lp.node_cap;
    for (var s = 0u; s < node_lens[i]; s++) {
        let f = node_slots[base + s];
        acc += vec3<f32>(slots[3u * f], slots[3u * f + 1u], slots[3u * f + 2u]);
    }
    if (held(i)) {
        vput(AX, i, vec3<f32>(0.0));
    } else {
        let m = lp.cm * state[at(MASS, i)];
        vput(AX, i, m * vget(X, i) - lp.ck * acc);
    }
}

// The first damped-Jacobi sweep from zero: X = omega DINV B.
@compute @workgroup_size(64)
fn smooth_first(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= lp.n) {
        return;
    }
    vput(X, i, lp.omega * vget(DINV, i) * vget(B, i));
}

// A damped-Jacobi sweep after AX = A X: X += omega DINV (B - AX).
@compute @workgroup_size(64)
fn smooth_next(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= lp.n) {
        return;
    }
    vput(X, i, vget(X, i) + lp.omega * vget(DINV, i) * (vget(B, i) - vget(AX, i)));
}

// T = B - AX, zero where held.
@compute @workgroup_size(64)
fn residual(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= lp.n) {
        return;
    }
    if (held(i)) {
        vput(T, i, vec3<f32>(0.0));
    } else {
        vput(T, i, vget(B, i) - vget(AX, i));
    }
}

@compute @workgroup_size(64)
fn zero_x(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= lp.n) {
        return;
    }
    vput(X, i, vec3<f32>(0.0));
}
