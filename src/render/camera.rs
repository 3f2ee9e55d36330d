//! An orbit camera around a target point, in a z-up world (the recording's axes turned so
//! that its up axis is +z; see [`super::scene::to_z_up`]).

use glam::{Mat4, Vec3};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrbitCamera {
    pub target_mm: Vec3,
    pub distance_mm: f32,
    /// Angle of the eye around +z, from +x.
    pub yaw_rad: f32,
    /// Elevation of the eye above the floor plane.
    pub pitch_rad: f32,
    pub fov_y_rad: f32,
}

impl Default for OrbitCamera {
    fn default() -> Self {
        OrbitCamera {
            target_mm: Vec3::new(0.0, 0.0, 900.0),
            distance_mm: 4000.0,
            yaw_rad: -0.9,
            pitch_rad: 0.35,
            fov_y_rad: 45f32.to_radians(),
        }
    }
}

impl OrbitCamera {
    /// A camera looking at a box (min, max corners, mm) from the default direction, far
    /// enough to see all of it.
    pub fn framing(min_mm: Vec3, max_mm: Vec3) -> OrbitCamera {
        let centre = (min_mm + max_mm) * 0.5;
        let radius = ((max_mm - min_mm).length() * 0.5).max(500.0);
        let c = OrbitCamera::default();
        OrbitCamera {
            target_mm: centre,
            distance_mm: radius / (c.fov_y_rad * 0.5).tan() * 1.1,
            ..c
        }
    }

    pub fn eye_mm(&self) -> Vec3 {
        let (sy, cy) = self.yaw_rad.sin_cos();
        let (sp, cp) = self.pitch_rad.sin_cos();
        self.target_mm + self.distance_mm * Vec3::new(cp * cy, cp * sy, sp)
    }

    pub fn view_from_world(&self) -> Mat4 {
        glam::camera::rh::view::look_at_mat4(self.eye_mm(), self.target_mm, Vec3::Z)
    }

    /// Perspective with depth 0..1 (wgpu's clip space).
    pub fn clip_from_view(&self, aspect: f32) -> Mat4 {
        let near = (self.distance_mm * 0.01).max(1.0);
        let far = self.distance_mm * 20.0 + 20_000.0;
        glam::camera::rh::proj::directx::perspective(self.fov_y_rad, aspect.max(1e-3), near, far)
    }

    pub fn clip_from_world(&self, aspect: f32) -> Mat4 {
        self.clip_from_view(aspect) * self.view_from_world()
    }

    /// Turns the camera by a drag (radians).
    pub fn orbit(&mut self, d_yaw_rad: f32, d_pitch_rad: f32) {
        self.yaw_rad += d_yaw_rad;
        self.pitch_rad = (self.pitch_rad + d_pitch_rad).clamp(-1.5, 1.5);
    }

    /// Moves the target in the view plane by a drag of `dx, dy` viewport fractions.
    pub fn pan(&mut self, dx: f32, dy: f32) {
        let forward = (self.target_mm - self.eye_mm()).normalize_or_zero();
        let right = forward.cross(Vec3::Z).normalize_or_zero();
        let up = right.cross(forward);
        let span = 2.0 * self.distance_mm * (self.fov_y_rad * 0.5).tan();
        self.target_mm += (-dx * right + dy * up) * span;
    }

    /// Multiplies the distance by `factor` (< 1 comes closer).
    pub fn zoom(&mut self, factor: f32) {
        self.distance_mm = (self.distance_mm * factor).clamp(50.0, 200_000.0);
    }

    /// Screen position (pixels from the top left of a `w` x `h` viewport) of a world point,
    /// None when behind the camera.
    pub fn project(&self, p_mm: Vec3, w: f32, h: f32) -> Option<[f32; 2]> {
        let c = self.clip_from_world(w / h) * p_mm.extend(1.0);
        if c.w <= 0.0 {
            return None;
        }
        let (x, y) = (c.x / c.w, c.y / c.w);
        Some([(x + 1.0) * 0.5 * w, (1.0 - y) * 0.5 * h])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_target_projects_to_the_centre_and_up_is_up() {
        let c = OrbitCamera::default();
        let [x, y] = c.project(c.target_mm, 800.0, 600.0).unwrap();
        assert!((x - 400.0).abs() < 1e-3 && (y - 300.0).abs() < 1e-3);
        let [_, y_up] = c
            .project(c.target_mm + Vec3::Z * 100.0, 800.0, 600.0)
            .unwrap();
        assert!(y_up < 300.0, "a point above the target is higher on screen");
        // Behind the eye: not projected.
        let behind = c.eye_mm() + (c.eye_mm() - c.target_mm);
        assert!(c.project(behind, 800.0, 600.0).is_none());
    }

    #[test]
    fn framing_sees_the_whole_box() {
        let (min, max) = (
            Vec3::new(-3000.0, -2000.0, 0.0),
            Vec3::new(3000.0, 2000.0, 1800.0),
        );
        let c = OrbitCamera::framing(min, max);
        for x in [min.x, max.x] {
            for y in [min.y, max.y] {
                for z in [min.z, max.z] {
                    let [px, py] = c.project(Vec3::new(x, y, z), 1280.0, 800.0).unwrap();
                    assert!((0.0..1280.0).contains(&px) && (0.0..800.0).contains(&py));
                }
            }
        }
    }
}
