// Pass 1 of the matrix-free K p (linear or corotational elasticity + hourglass penalty), one
// invocation per integration point: writes the force the point exerts on each node of its row
// into slots[(point * cap + slot) * 3 + axis]. Mirrors `point_kernel` in src/solver/kernels.rs.
// A second entry point, `rotations`, updates each point's corotational frame from u (the polar
// decomposition of F = I + grad u, as `update_rotations` does on the CPU).

struct Params {
    point_count: u32,
    cap: u32,
    node_count: u32,
    corot: u32,  // 1: rotate the strain by the point's frame
    lambda: f32,
    mu: f32,
    two_h2: f32,
    rest: f32,   // 1: add the corotated rest term sym(R^T) - I (the force at u, not K u)
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> point_nodes: array<u32>;
// per point: R row-major (9 floats)
@group(0) @binding(2) var<storage, read_write> rot: array<f32>;
@group(0) @binding(3) var<storage, read> phi: array<f32>;
@group(0) @binding(4) var<storage, read> grad: array<f32>;
// per point, as 32-bit words: [x, y, z, volume] (f32 bits), [penalty k (f32 bits),
// symmetric (0/1), row length, 0]. Integers stay integers: a float carrying small integer bits
// is a subnormal, which WGSL allows an implementation to flush to zero.
@group(0) @binding(5) var<storage, read> point_info: array<vec4<u32>>;
@group(0) @binding(6) var<storage, read> node_rest: array<f32>;
@group(0) @binding(7) var<storage, read> u: array<f32>;
@group(0) @binding(8) var<storage, read_write> slots: array<f32>;

fn load3(i: u32) -> vec3<f32> {
    return vec3<f32>(u[3u * i], u[3u * i + 1u], u[3u * i + 2u]);
}

fn rest3(i: u32) -> vec3<f32> {
    return vec3<f32>(node_rest[3u * i], node_rest[3u * i + 1u], node_rest[3u * i + 2u]);
}

fn grad3(s: u32) -> vec3<f32> {
    return vec3<f32>(grad[3u * s], grad[3u * s + 1u], grad[3u * s + 2u]);
}

fn store3(s: u32, f: vec3<f32>) {
    slots[3u * s] = f.x;
    slots[3u * s + 1u] = f.y;
    slots[3u * s + 2u] = f.z;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let p = gid.x;
    if (p >= params.point_count) {
        return;
    }
    let info0 = bitcast<vec4<f32>>(point_info[2u * p]);
    let info1 = point_info[2u * p + 1u];
    let n = info1.z;
    let base = p * params.cap;
    let xc = info0.xyz;
    let vol = info0.w;
    let k = bitcast<f32>(info1.x);
    let symmetric = info1.y != 0u;

    // H rows: h_a = sum_s u_s[a] grad_s; ubar = sum_s phi_s u_s
    var h0 = vec3<f32>(0.0);
    var h1 = vec3<f32>(0.0);
    var h2 = vec3<f32>(0.0);
    var ubar = vec3<f32>(0.0);
    for (var s = 0u; s < n; s++) {
        let un = load3(point_nodes[base + s]);
        let g = grad3(base + s);
        h0 += un.x * g;
        h1 += un.y * g;
        h2 += un.z * g;
        ubar += phi[base + s] * un;
    }
    // strain (in the point's frame when corotational), stress, t = -V R sigma (rows)
    var m0 = h0;
    var m1 = h1;
    var m2 = h2;
    var r0 = vec3<f32>(1.0, 0.0, 0.0);
    var r1 = vec3<f32>(0.0, 1.0, 0.0);
    var r2 = vec3<f32>(0.0, 0.0, 1.0);
    if (params.corot == 1u) {
        r0 = vec3<f32>(rot[9u * p], rot[9u * p + 1u], rot[9u * p + 2u]);
        r1 = vec3<f32>(rot[9u * p + 3u], rot[9u * p + 4u], rot[9u * p + 5u]);
        r2 = vec3<f32>(rot[9u * p + 6u], rot[9u * p + 7u], rot[9u * p + 8u]);
        // M = R^T H: row a of M is sum_c R[c][a] h_c
        m0 = r0.x * h0 + r1.x * h1 + r2.x * h2;
        m1 = r0.y * h0 + r1.y * h1 + r2.y * h2;
        m2 = r0.z * h0 + r1.z * h1 + r2.z * h2;
        if (params.rest != 0.0) {
            // + R^T - I
            m0 += vec3<f32>(r0.x, r1.x, r2.x) - vec3<f32>(1.0, 0.0, 0.0);
            m1 += vec3<f32>(r0.y, r1.y, r2.y) - vec3<f32>(0.0, 1.0, 0.0);
            m2 += vec3<f32>(r0.z, r1.z, r2.z) - vec3<f32>(0.0, 0.0, 1.0);
        }
    }
    let e00 = m0.x;
    let e11 = m1.y;
    let e22 = m2.z;
    let e01 = 0.5 * (m0.y + m1.x);
    let e02 = 0.5 * (m0.z + m2.x);
    let e12 = 0.5 * (m1.z + m2.y);
    let tr = e00 + e11 + e22;
    let two_mu = 2.0 * params.mu;
    let s0 = vec3<f32>(two_mu * e00 + params.lambda * tr, two_mu * e01, two_mu * e02);
    let s1 = vec3<f32>(two_mu * e01, two_mu * e11 + params.lambda * tr, two_mu * e12);
    let s2 = vec3<f32>(two_mu * e02, two_mu * e12, two_mu * e22 + params.lambda * tr);
    // P = R sigma: row a of P is sum_c R[a][c] s_c
    var t0 = -vol * (r0.x * s0 + r0.y * s1 + r0.z * s2);
    var t1 = -vol * (r1.x * s0 + r1.y * s1 + r1.z * s2);
    var t2 = -vol * (r2.x * s0 + r2.y * s1 + r2.z * s2);

    if (k > 0.0 && symmetric) {
        // dx = 2 h^2 grad, S0 = S1 = 0: f = (t + 2 h^2 k H) g - k (u - ubar)
        let c = params.two_h2 * k;
        t0 += c * h0;
        t1 += c * h1;
        t2 += c * h2;
        for (var s = 0u; s < n; s++) {
            let un = load3(point_nodes[base + s]);
            let g = grad3(base + s);
            store3(base + s, vec3<f32>(dot(t0, g), dot(t1, g), dot(t2, g)) - k * (un - ubar));
        }
    } else if (k > 0.0) {
        // r = u - ubar - H dx; t += k r dx^T; s0 = k sum r; f = t g + phi s0 - k r
        var ks0 = vec3<f32>(0.0);
        for (var s = 0u; s < n; s++) {
            let node = point_nodes[base + s];
            let dx = rest3(node) - xc;
            let r = load3(node) - ubar - vec3<f32>(dot(h0, dx), dot(h1, dx), dot(h2, dx));
            let kr = k * r;
            ks0 += kr;
            t0 += kr.x * dx;
            t1 += kr.y * dx;
            t2 += kr.z * dx;
        }
        for (var s = 0u; s < n; s++) {
            let node = point_nodes[base + s];
            let dx = rest3(node) - xc;
            let r = load3(node) - ubar - vec3<f32>(dot(h0, dx), dot(h1, dx), dot(h2, dx));
            let g = grad3(base + s);
            store3(base + s, vec3<f32>(dot(t0, g), dot(t1, g), dot(t2, g)) + phi[base + s] * ks0 - k * r);
        }
    } else {
        for (var s = 0u; s < n; s++) {
            let g = grad3(base + s);
            store3(base + s, vec3<f32>(dot(t0, g), dot(t1, g), dot(t2, g)));
        }
    }
}

fn det3(a: vec3<f32>, b: vec3<f32>, c: vec3<f32>) -> f32 {
    return dot(a, cross(b, c));
}

// The polar rotation of F = I + grad u per point, by Higham's scaled Newton iteration in f32
// (the CPU runs the same iteration in f64). An inverted, singular or non-finite F (det <= 1e-9,
// or NaN) keeps the previous rotation, as on the CPU.
@compute @workgroup_size(64)
fn rotations(@builtin(global_invocation_id) gid: vec3<u32>) {
    let p = gid.x;
    if (p >= params.point_count) {
        return;
    }
    let n = point_info[2u * p + 1u].z;
    let base = p * params.cap;
    var f0 = vec3<f32>(1.0, 0.0, 0.0);
    var f1 = vec3<f32>(0.0, 1.0, 0.0);
    var f2 = vec3<f32>(0.0, 0.0, 1.0);
    for (var s = 0u; s < n; s++) {
        let un = load3(point_nodes[base + s]);
        let g = grad3(base + s);
        f0 += un.x * g;
        f1 += un.y * g;
        f2 += un.z * g;
    }
    let d0 = det3(f0, f1, f2);
    if (!(d0 > 1e-9) || !(d0 < 1e30)) {
        return;
    }
    var x0 = f0;
    var x1 = f1;
    var x2 = f2;
    for (var it = 0u; it < 12u; it++) {
        let d = det3(x0, x1, x2);
        // X^-T rows = cofactor rows / det
        let c0 = cross(x1, x2) / d;
        let c1 = cross(x2, x0) / d;
        let c2 = cross(x0, x1) / d;
        let fx = sqrt(dot(x0, x0) + dot(x1, x1) + dot(x2, x2));
        let fc = sqrt(dot(c0, c0) + dot(c1, c1) + dot(c2, c2));
        let gamma = sqrt(fc / fx);
        let n0 = 0.5 * (gamma * x0 + c0 / gamma);
        let n1 = 0.5 * (gamma * x1 + c1 / gamma);
        let n2 = 0.5 * (gamma * x2 + c2 / gamma);
        let change = dot(n0 - x0, n0 - x0) + dot(n1 - x1, n1 - x1) + dot(n2 - x2, n2 - x2);
        x0 = n0;
        x1 = n1;
        x2 = n2;
        if (change < 1e-14) {
            break;
        }
    }
    rot[9u * p] = x0.x;
    rot[9u * p + 1u] = x0.y;
    rot[9u * p + 2u] = x0.z;
    rot[9u * p + 3u] = x1.x;
    rot[9u * p + 4u] = x1.y;
    rot[9u * p + 5u] = x1.z;
    rot[9u * p + 6u] = x2.x;
    rot[9u * p + 7u] = x2.y;
    rot[9u * p + 8u] = x2.z;
}
