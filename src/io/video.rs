//! Writers of rendered frames: a folder of PNG images, an MP4 movie (H.264 from OpenH264,
//! muxed by muxide; the `h264` feature), an animated GIF. Each writes beside its target and
//! appears under the target's name only when finished: a failed or cancelled export
//! (the writer dropped before [`FrameWriter::finish`]) leaves nothing behind.

use super::IoError;
use super::atomic::{AtomicDir, AtomicFile};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where and how frames are written.
#[derive(Clone, Debug, PartialEq)]
pub enum VideoTarget {
    /// `DIR/frame_000001.png`, ...
    Frames(PathBuf),
    Mp4(PathBuf),
    Gif(PathBuf),
}

impl VideoTarget {
    pub fn path(&self) -> &Path {
        match self {
            VideoTarget::Frames(p) | VideoTarget::Mp4(p) | VideoTarget::Gif(p) => p,
        }
    }

    /// What it is, for messages: "PNG frames", "MP4", "GIF".
    pub fn kind(&self) -> &'static str {
        match self {
            VideoTarget::Frames(_) => "PNG frames",
            VideoTarget::Mp4(_) => "MP4",
            VideoTarget::Gif(_) => "GIF",
        }
    }

    /// Whether this build can write it (MP4 needs the `h264` feature).
    pub fn available(&self) -> bool {
        !matches!(self, VideoTarget::Mp4(_)) || cfg!(feature = "h264")
    }
}

/// Frames of one size, pushed in order, then finished.
pub struct FrameWriter {
    target: VideoTarget,
    w: u32,
    h: u32,
    fps: f64,
    frames: usize,
    inner: Inner,
    backup: bool,
}

enum Inner {
    Frames(AtomicDir),
    #[cfg(feature = "h264")]
    Mp4(Box<Mp4State>),
    Gif(Box<gif::Encoder<AtomicFile>>),
}

#[cfg(feature = "h264")]
struct Mp4State {
    encoder: openh264::encoder::Encoder,
    muxer: muxide::api::Muxer<AtomicFile>,
    yuv: openh264::formats::YUVBuffer,
    packet: Vec<u8>,
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.writer().write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.writer().flush()
    }
}

impl FrameWriter {
    /// Starts writing `w` x `h` frames at `fps` to `target`. Checks what can be checked
    /// before any frame is rendered: the format is available, the size suits it (H.264
    /// wants even sides), the folder beside the target is writable.
    pub fn create(
        target: VideoTarget,
        w: u32,
        h: u32,
        fps: f64,
        backup: bool,
    ) -> Result<FrameWriter, IoError> {
        let path = target.path().to_owned();
        if !target.available() {
            return Err(IoError::format(
                &path,
                "this build of mocapfix has no MP4 writer (built without the `h264` feature); write PNG frames or a GIF",
            ));
        }
        if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
            return Err(IoError::format(
                &path,
                format!("frame rate {fps}: give 1 to 1000 frames per second"),
            ));
        }
        if w == 0 || h == 0 {
            return Err(IoError::format(&path, format!("image size {w} x {h}")));
        }
        let inner = match &target {
            VideoTarget::Frames(_) => Inner::Frames(AtomicDir::create(&path)?),
            VideoTarget::Gif(_) => {
                if w > u16::MAX as u32 || h > u16::MAX as u32 {
                    return Err(IoError::format(&path, "a GIF is at most 65535 pixels wide"));
                }
                let file = AtomicFile::create(&path)?;
                let mut enc = gif::Encoder::new(file, w as u16, h as u16, &[])
                    .map_err(|e| IoError::format(&path, e.to_string()))?;
                enc.set_repeat(gif::Repeat::Infinite)
                    .map_err(|e| IoError::format(&path, e.to_string()))?;
                Inner::Gif(Box::new(enc))
            }
            #[cfg(feature = "h264")]
            VideoTarget::Mp4(_) => {
                if w % 2 == 1 || h % 2 == 1 {
                    return Err(IoError::format(
                        &path,
                        format!(
                            "image size {w} x {h}: an MP4 (H.264) needs an even width and height"
                        ),
                    ));
                }
                Inner::Mp4(Box::new(Mp4State::new(&path, w, h, fps)?))
            }
            #[cfg(not(feature = "h264"))]
            VideoTarget::Mp4(_) => unreachable!("checked by available()"),
        };
        Ok(FrameWriter {
            target,
            w,
            h,
            fps,
            frames: 0,
            inner,
            backup,
        })
    }

    /// Adds a frame: `w * h * 4` bytes of sRGB RGBA, rows top to bottom.
    pub fn push(&mut self, rgba: &[u8]) -> Result<(), IoError> {
        let path = self.target.path().to_owned();
        if rgba.len() != (self.w * self.h * 4) as usize {
            return Err(IoError::format(
                &path,
                format!(
                    "a frame of {} bytes, expected {} x {} x 4",
                    rgba.len(),
                    self.w,
                    self.h
                ),
            ));
        }
        let k = self.frames;
        match &mut self.inner {
            Inner::Frames(dir) => {
                let png = encode_png(self.w, self.h, rgba)
                    .map_err(|e| IoError::format(&path, e.to_string()))?;
                let file = dir.dir().join(format!("frame_{:06}.png", k + 1));
                std::fs::write(&file, png).map_err(|e| IoError::os(&file, e))?;
            }
            Inner::Gif(enc) => {
                // Delays are in hundredths of a second: spread the rounding so the movie
                // keeps time (30 fps: 3, 3, 4, 3, 3, 4, ...).
                let at = |k: usize| (k as f64 * 100.0 / self.fps).round() as u16;
                let mut pixels = rgba.to_vec();
                let mut frame =
                    gif::Frame::from_rgba_speed(self.w as u16, self.h as u16, &mut pixels, 10);
                frame.delay = at(k + 1).saturating_sub(at(k)).max(1);
                enc.write_frame(&frame)
                    .map_err(|e| IoError::format(&path, e.to_string()))?;
            }
            #[cfg(feature = "h264")]
            Inner::Mp4(state) => state.push(&path, rgba, self.w, self.h, k, self.fps)?,
        }
        self.frames += 1;
        Ok(())
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Completes the output and gives it its name; returns the path written.
    pub fn finish(self) -> Result<PathBuf, IoError> {
        let path = self.target.path().to_owned();
        if self.frames == 0 {
            return Err(IoError::format(&path, "no frames to write"));
        }
        match self.inner {
            Inner::Frames(dir) => dir.commit(self.backup)?,
            Inner::Gif(enc) => {
                let file = enc
                    .into_inner()
                    .map_err(|e| IoError::format(&path, e.to_string()))?;
                file.commit(self.backup)?;
            }
            #[cfg(feature = "h264")]
            Inner::Mp4(state) => {
                let mut muxer = state.muxer;
                muxer
                    .finish_in_place()
                    .map_err(|e| IoError::format(&path, format!("MP4: {e}")))?;
                muxer.into_writer().commit(self.backup)?;
            }
        }
        Ok(path)
    }
}

#[cfg(feature = "h264")]
impl Mp4State {
    fn new(path: &Path, w: u32, h: u32, fps: f64) -> Result<Mp4State, IoError> {
        use openh264::encoder::{
            BitRate, EncoderConfig, FrameRate, IntraFramePeriod, QpRange, RateControlMode,
        };
        let h264 = |e: openh264::Error| IoError::format(path, format!("H.264 encoder: {e}"));
        // Rate control that keeps every frame (the bit-rate modes need frame skipping): a
        // quantiser range that keeps thin lines sharp on the dark background, with the bit
        // rate as a guide (about 0.15 bits per pixel and frame).
        let bps = ((w as f64 * h as f64 * fps * 0.15) as u32).clamp(500_000, 60_000_000);
        let config = EncoderConfig::new()
            .rate_control_mode(RateControlMode::Off)
            .qp(QpRange::new(18, 30))
            .bitrate(BitRate::from_bps(bps))
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            // Every frame is encoded: the movie has exactly as many frames as were pushed.
            .skip_frames(false)
            .intra_frame_period(IntraFramePeriod::from_num_frames(
                (fps * 2.0).round().max(1.0) as u32,
            ));
        let encoder = openh264::encoder::Encoder::with_api_config(
            openh264::OpenH264API::from_source(),
            config,
        )
        .map_err(h264)?;
        let file = AtomicFile::create(path)?;
        let muxer = muxide::api::MuxerBuilder::new(file)
            .video(muxide::api::VideoCodec::H264, w, h, fps)
            .build()
            .map_err(|e| IoError::format(path, format!("MP4: {e}")))?;
        Ok(Mp4State {
            encoder,
            muxer,
            yuv: openh264::formats::YUVBuffer::new(w as usize, h as usize),
            packet: Vec::new(),
        })
    }

    fn push(
        &mut self,
        path: &Path,
        rgba: &[u8],
        w: u32,
        h: u32,
        k: usize,
        fps: f64,
    ) -> Result<(), IoError> {
        use openh264::encoder::FrameType;
        let source = openh264::formats::RgbaSliceU8::new(rgba, (w as usize, h as usize));
        self.yuv.read_rgba8(source);
        let bits = self
            .encoder
            .encode(&self.yuv)
            .map_err(|e| IoError::format(path, format!("H.264 encoder: {e}")))?;
        let key = matches!(bits.frame_type(), FrameType::IDR | FrameType::I);
        self.packet.clear();
        bits.write_vec(&mut self.packet);
        if self.packet.is_empty() {
            return Err(IoError::format(
                path,
                format!("H.264 encoder skipped frame {}", k + 1),
            ));
        }
        self.muxer
            .write_video(k as f64 / fps, &self.packet, key)
            .map_err(|e| IoError::format(path, format!("MP4: {e}")))
    }
}

/// PNG bytes of an sRGB RGBA image (`w * h * 4` bytes, rows top to bottom).
pub fn encode_png(w: u32, h: u32, rgba: &[u8]) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgba);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        let mut writer = enc.write_header()?;
        writer.write_image_data(rgba)?;
    }
    Ok(out)
}
