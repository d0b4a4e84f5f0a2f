// The coarsest level's direct solve: X[dof c] = sum_k inverse[c, k] B[dof k] over its free DOFs
// (dof q = 3 node + axis), one invocation a row of the dense inverse of its factored operator.
struct DirectParams {
    dofs: u32,
    n: u32,      // the coarsest level's nodes
    b_vec: u32,
    x_vec: u32,
}

@group(0) @binding(0) var<uniform> dp: DirectParams;
@group(0) @binding(1) var<storage, read> inv: array<f32>;
@group(0) @binding(2) var<storage, read> dof_index: array<u32>;
@group(0) @binding(3) var<storage, read_write> level: array<f32>;

@compute @workgroup_size(64)
fn direct(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= dp.dofs) {
        return;
    }
    var s = 0.0;
    let base = c * dp.dofs;
    for (var k = 0u; k < dp.dofs; k++) {
        s += inv[base + k] * level[dp.b_vec * dp.n * 3u + dof_index[k]];
    }
    level[dp.x_vec * dp.n * 3u + dof_index[c]] = s;
}
