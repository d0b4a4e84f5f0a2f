// Pass 1 of the matrix-free K p (linear elasticity + hourglass penalty), one invocation per
// integration point: writes the force the point exerts on each node of its row into
// slots[(point * cap + slot) * 3 + axis]. Mirrors `point_kernel` in src/solver/kernels.rs.

struct Params {
    point_count: u32,
    cap: u32,
    node_count: u32,
    _pad: u32,
    lambda: f32,
    mu: f32,
    two_h2: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> point_nodes: array<u32>;
@group(0) @binding(2) var<storage, read> point_lens: array<u32>;
@group(0) @binding(3) var<storage, read> phi: array<f32>;
@group(0) @binding(4) var<storage, read> grad: array<f32>;
// per point: [x, y, z, volume], [penalty k, symmetric (0/1), 0, 0]
@group(0) @binding(5) var<storage, read> point_info: array<vec4<f32>>;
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
    let n = point_lens[p];
    let base = p * params.cap;
    let info0 = point_info[2u * p];
    let info1 = point_info[2u * p + 1u];
    let xc = info0.xyz;
    let vol = info0.w;
    let k = info1.x;
    let symmetric = info1.y != 0.0;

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
    // strain, stress, t = -V sigma (rows)
    let e00 = h0.x;
    let e11 = h1.y;
    let e22 = h2.z;
    let e01 = 0.5 * (h0.y + h1.x);
    let e02 = 0.5 * (h0.z + h2.x);
    let e12 = 0.5 * (h1.z + h2.y);
    let tr = e00 + e11 + e22;
    let two_mu = 2.0 * params.mu;
    var t0 = -vol * vec3<f32>(two_mu * e00 + params.lambda * tr, two_mu * e01, two_mu * e02);
    var t1 = -vol * vec3<f32>(two_mu * e01, two_mu * e11 + params.lambda * tr, two_mu * e12);
    var t2 = -vol * vec3<f32>(two_mu * e02, two_mu * e12, two_mu * e22 + params.lambda * tr);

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
        var s0 = vec3<f32>(0.0);
        for (var s = 0u; s < n; s++) {
            let node = point_nodes[base + s];
            let dx = rest3(node) - xc;
            let r = load3(node) - ubar - vec3<f32>(dot(h0, dx), dot(h1, dx), dot(h2, dx));
            let kr = k * r;
            s0 += kr;
            t0 += kr.x * dx;
            t1 += kr.y * dx;
            t2 += kr.z * dx;
        }
        for (var s = 0u; s < n; s++) {
            let node = point_nodes[base + s];
            let dx = rest3(node) - xc;
            let r = load3(node) - ubar - vec3<f32>(dot(h0, dx), dot(h1, dx), dot(h2, dx));
            let g = grad3(base + s);
            store3(base + s, vec3<f32>(dot(t0, g), dot(t1, g), dot(t2, g)) + phi[base + s] * s0 - k * r);
        }
    } else {
        for (var s = 0u; s < n; s++) {
            let g = grad3(base + s);
            store3(base + s, vec3<f32>(dot(t0, g), dot(t1, g), dot(t2, g)));
        }
    }
}
