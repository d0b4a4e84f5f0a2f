// The CG loop's gate: before each iteration, the indirect dispatch arguments of the loop's
// passes are set to their full workgroup counts while the solve runs and to zero once the
// convergence latch (scalars[7], see pcg.wgsl) is set, so the iterations of a step's budget
// left after convergence cost only their dispatch calls.

const S_DONE: u32 = 7u;

@group(0) @binding(0) var<storage, read> scalars: array<f32>;
// the workgroup count each argument entry stands for
@group(0) @binding(1) var<storage, read> sizes: array<u32>;
// per entry: (x, y, z) workgroups
@group(0) @binding(2) var<storage, read_write> args: array<u32>;

@compute @workgroup_size(64)
fn gate(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x;
    if (k >= arrayLength(&sizes)) {
        return;
    }
    let on = scalars[S_DONE] == 0.0;
    args[3u * k] = select(0u, sizes[k], on);
    args[3u * k + 1u] = 1u;
    args[3u * k + 2u] = 1u;
}
