// The scene's shaders: markers as shaded sphere impostors (or rings, for filled samples) on
// camera-facing quads, and lines. One uniform block: the camera.

struct Camera {
    clip_from_world: mat4x4<f32>,
    view_from_world: mat4x4<f32>,
    clip_from_view: mat4x4<f32>,
};

@group(0) @binding(0) var<uniform> camera: Camera;

struct PointOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) uv: vec2<f32>,
    @location(1) colour: vec4<f32>,
    @location(2) @interpolate(flat) style: u32,
};

@vertex
fn point_vs(
    @builtin(vertex_index) vi: u32,
    @location(0) centre: vec3<f32>,
    @location(1) radius: f32,
    @location(2) colour: vec4<f32>,
    @location(3) style: u32,
) -> PointOut {
    // Two triangles of a quad around the centre, in view space.
    var corners = array<vec2<f32>, 6>(
        vec2(-1.0, -1.0), vec2(1.0, -1.0), vec2(1.0, 1.0),
        vec2(-1.0, -1.0), vec2(1.0, 1.0), vec2(-1.0, 1.0),
    );
    let uv = corners[vi];
    let centre_in_view = camera.view_from_world * vec4(centre, 1.0);
    // Pulled towards the eye by the radius, so a sphere is not cut by the lines through it.
    let p = centre_in_view.xyz + vec3(uv * radius, radius);
    var out: PointOut;
    out.clip = camera.clip_from_view * vec4(p, 1.0);
    out.uv = uv;
    out.colour = colour;
    out.style = style;
    return out;
}

@fragment
fn point_fs(in: PointOut) -> @location(0) vec4<f32> {
    let d2 = dot(in.uv, in.uv);
    if d2 > 1.0 {
        discard;
    }
    if in.style == 1u {
        // Hollow: a ring, for samples a stage filled.
        if d2 < 0.45 {
            discard;
        }
        return vec4(in.colour.rgb, 1.0);
    }
    if in.style == 2u {
        // Flat disc (selection halo, ghosts).
        return vec4(in.colour.rgb, 1.0);
    }
    let n = vec3(in.uv.x, in.uv.y, sqrt(1.0 - d2));
    let light = normalize(vec3(-0.4, 0.6, 0.7));
    let diffuse = max(dot(n, light), 0.0);
    let specular = pow(max(dot(reflect(-light, n), vec3(0.0, 0.0, 1.0)), 0.0), 24.0);
    let c = in.colour.rgb * (0.35 + 0.65 * diffuse) + vec3(0.35 * specular);
    return vec4(c, 1.0);
}

struct LineOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) colour: vec4<f32>,
};

@vertex
fn line_vs(@location(0) pos: vec3<f32>, @location(1) colour: vec4<f32>) -> LineOut {
    var out: LineOut;
    out.clip = camera.clip_from_world * vec4(pos, 1.0);
    out.colour = colour;
    return out;
}

@fragment
fn line_fs(in: LineOut) -> @location(0) vec4<f32> {
    return in.colour;
}

