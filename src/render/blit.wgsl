// Copies the rendered scene into egui's pass (the viewport's rectangle).
struct BlitOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) uv: vec2<f32>,
};

@vertex
fn blit_vs(@builtin(vertex_index) vi: u32) -> BlitOut {
    let uv = vec2(f32((vi << 1u) & 2u), f32(vi & 2u));
    var out: BlitOut;
    out.clip = vec4(uv * vec2(2.0, -2.0) + vec2(-1.0, 1.0), 0.0, 1.0);
    out.uv = uv;
    return out;
}

@group(0) @binding(0) var scene_texture: texture_2d<f32>;
@group(0) @binding(1) var scene_sampler: sampler;

// Into an sRGB target: the hardware encodes.
@fragment
fn blit_fs(in: BlitOut) -> @location(0) vec4<f32> {
    return textureSample(scene_texture, scene_sampler, in.uv);
}

// Into a linear target (egui's usual one, holding sRGB-encoded values): encode here.
@fragment
fn blit_fs_encode(in: BlitOut) -> @location(0) vec4<f32> {
    let c = textureSample(scene_texture, scene_sampler, in.uv);
    let lo = c.rgb * 12.92;
    let hi = 1.055 * pow(c.rgb, vec3(1.0 / 2.4)) - 0.055;
    return vec4(select(hi, lo, c.rgb <= vec3(0.0031308)), 1.0);
}
