//! Playback state, kept outside the timeline widget that shows it.

/// Playback position, speed and loop range.
#[derive(Clone, Debug, PartialEq)]
pub struct TimeControl {
    pub frame: usize,
    pub playing: bool,
    pub speed: f64,
    /// Playback loops within these frames (inclusive) when set.
    pub loop_range: Option<(usize, usize)>,
    /// Fractional frames carried between UI frames while playing.
    carry: f64,
}

impl Default for TimeControl {
    fn default() -> Self {
        TimeControl {
            frame: 0,
            playing: true,
            speed: 1.0,
            loop_range: None,
            carry: 0.0,
        }
    }
}

pub const MIN_SPEED: f64 = 0.1;
pub const MAX_SPEED: f64 = 4.0;

impl TimeControl {
    fn range(&self, frames: usize) -> (usize, usize) {
        match self.loop_range {
            Some((a, b)) if a < b && b < frames => (a, b),
            _ => (0, frames.saturating_sub(1)),
        }
    }

    /// Advances playback by `dt_s` of wall time, looping at the end of the range.
    pub fn tick(&mut self, dt_s: f64, rate_hz: f64, frames: usize) {
        if !self.playing || frames == 0 {
            return;
        }
        let (a, b) = self.range(frames);
        self.carry += dt_s * self.speed * rate_hz;
        let whole = self.carry.floor();
        self.carry -= whole;
        let span = b - a + 1;
        let f = if (a..=b).contains(&self.frame) {
            self.frame
        } else {
            a
        };
        self.frame = a + (f - a + whole as usize) % span;
    }

    pub fn step(&mut self, delta: i64, frames: usize) {
        if frames == 0 {
            return;
        }
        let f = (self.frame as i64 + delta).clamp(0, frames as i64 - 1);
        self.frame = f as usize;
        self.carry = 0.0;
    }

    /// Playing from the first frame at `speed`.
    pub fn at_speed(speed: f64) -> TimeControl {
        let mut t = TimeControl::default();
        t.set_speed(speed);
        t
    }

    pub fn set_speed(&mut self, speed: f64) {
        self.speed = speed.clamp(MIN_SPEED, MAX_SPEED);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_control_plays_loops_and_steps() {
        let mut t = TimeControl::default();
        t.tick(0.5, 100.0, 1000);
        assert_eq!(t.frame, 50);
        t.speed = 2.0;
        // 5 s at 2x is 1000 frames: a whole loop brings it back to frame 50.
        t.tick(5.0, 100.0, 1000);
        assert_eq!(t.frame, 50);
        t.tick(0.25, 100.0, 1000);
        assert_eq!(t.frame, 100);
        t.step(-100, 1000);
        assert_eq!(t.frame, 0);
        t.step(5000, 1000);
        assert_eq!(t.frame, 999);
        t.playing = false;
        t.tick(1.0, 100.0, 1000);
        assert_eq!(t.frame, 999);
        t.set_speed(100.0);
        assert_eq!(t.speed, MAX_SPEED);
    }

    #[test]
    fn a_loop_range_keeps_playback_inside_it() {
        let mut t = TimeControl {
            loop_range: Some((100, 199)),
            ..Default::default()
        };
        // Outside the range: playback jumps into it.
        t.tick(0.01, 100.0, 1000);
        assert_eq!(t.frame, 101);
        t.tick(1.0, 100.0, 1000);
        assert_eq!(t.frame, 101, "100 frames later, once round the loop");
        // A range past the end is ignored.
        t.loop_range = Some((100, 5000));
        t.frame = 990;
        t.tick(0.2, 100.0, 1000);
        assert_eq!(t.frame, 10);
    }
}
