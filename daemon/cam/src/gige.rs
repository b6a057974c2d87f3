//! A GigE Vision camera through Aravis (Debian's libaravis-0.8, the open
//! GenICam stack): opened by IP address or device name, configured through
//! its GenICam features, streamed over GVSP into a pool of buffers with
//! packet resend and an automatic socket buffer.
//!
//! Opening a camera allocates (GenICam's XML, the stream's threads and
//! buffers); a frame does not: [`GigeCamera::next`] pops a buffer the
//! stream filled, [`GigeCamera::describe`] reads its geometry and borrows
//! its pixels in place, and [`GigeCamera::give_back`] returns it to the pool.
//! (The stream's own receive thread is Aravis's, outside the loop.)
//!
//! Frame ids: GVSP's are 16 bits and skip 0; they are unwrapped into a
//! 64-bit count, and a gap is counted as dropped frames, with the stream's
//! underruns (frames lost for want of a free buffer).

// The pixels of a buffer are borrowed through aravis-sys, since the safe
// accessor copies them into a Vec: each use is commented.
#![allow(unsafe_code)]

use crate::config::{CamConfig, Source, Timestamp};
use aravis::glib::prelude::Cast;
use aravis::glib::translate::ToGlibPtr;
use aravis::prelude::*;
use ipc_types::frame::{FrameInfo, PIXEL_MONO8, PIXEL_MONO16};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Opening or configuring the camera failed.
#[derive(Debug, thiserror::Error)]
pub enum GigeError {
    /// No camera answers to the name or address.
    #[error("no GigE Vision camera `{name}`: {reason}")]
    NotFound {
        /// What was asked for.
        name: String,
        /// Aravis's answer.
        reason: String,
    },
    /// The camera opened, but its stream could not be set up.
    #[error("camera `{name}`: {what}: {reason}")]
    Stream {
        /// The camera.
        name: String,
        /// The step that failed.
        what: &'static str,
        /// Aravis's answer.
        reason: String,
    },
}

/// What [`GigeCamera::next`] found.
#[derive(Debug)]
pub enum Next {
    /// A complete frame.
    Frame(aravis::Buffer),
    /// A frame the stream could not complete (missing packets after
    /// resend, a timeout, a size mismatch): give it back unused.
    Incomplete(aravis::Buffer),
    /// Nothing within the wait.
    Nothing,
    /// The camera's control channel is lost.
    Lost,
}

/// An open, streaming camera.
#[derive(Debug)]
pub struct GigeCamera {
    camera: aravis::Camera,
    stream: aravis::Stream,
    lost: Arc<AtomicBool>,
    name: String,
    exposure_ns: u64,
    frame_rate_hz: f64,
    timestamp: Timestamp,
    /// The last GVSP frame id, and the 64-bit count it maps to.
    last_wire_id: Option<u64>,
    frame_count: u64,
    underruns: u64,
    gaps: u64,
    /// Features the camera refused at start-up, by name.
    refused: Vec<String>,
    /// Set once the camera is found gone: nothing more is sent to it.
    gone: bool,
}

/// CLOCK_REALTIME − CLOCK_MONOTONIC now, ns (signed): maps the camera's
/// clock onto the loop's.
fn realtime_minus_monotonic() -> i128 {
    let real = rustix::time::clock_gettime(rustix::time::ClockId::Realtime);
    let mono = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    let ns =
        |t: rustix::time::Timespec| i128::from(t.tv_sec) * 1_000_000_000 + i128::from(t.tv_nsec);
    ns(real) - ns(mono)
}

impl GigeCamera {
    /// Opens the camera of `source` and starts streaming with `config`.
    pub fn open(source: &Source, config: &CamConfig) -> Result<Self, GigeError> {
        let name = match source {
            Source::GigeAddress(a) => a.clone(),
            Source::GigeName(n) => n.clone(),
            Source::Shm => {
                return Err(GigeError::NotFound {
                    name: "shm".into(),
                    reason: "not a GigE Vision source".into(),
                });
            }
        };
        let camera = aravis::Camera::new(Some(&name)).map_err(|e| GigeError::NotFound {
            name: name.clone(),
            reason: e.to_string(),
        })?;
        let stream_err = |what: &'static str| {
            let name = name.clone();
            move |e: aravis::glib::Error| GigeError::Stream {
                name,
                what,
                reason: e.to_string(),
            }
        };
        let mut refused = Vec::new();
        let c = &config.camera;
        let g = &config.gige;
        // A value outside a feature's range is refused (and counted), not
        // written: Aravis's default writes it unchecked.
        camera.set_range_check_policy(aravis::RangeCheckPolicy::Enable);
        camera.set_access_check_policy(aravis::AccessCheckPolicy::Enable);
        let _ = camera.stop_acquisition();
        let mut refuse = |feature: &str, r: Result<(), aravis::glib::Error>| {
            if let Err(e) = r {
                refused.push(format!("{feature}: {e}"));
            }
        };
        let format = if config.pixel_code() == PIXEL_MONO16 {
            aravis::PixelFormat::MONO_16
        } else {
            aravis::PixelFormat::MONO_8
        };
        refuse("PixelFormat", camera.set_pixel_format(format));
        refuse(
            "OffsetX/OffsetY/Width/Height",
            camera.set_region(
                g.offset_x as i32,
                g.offset_y as i32,
                c.width as i32,
                c.height as i32,
            ),
        );
        refuse("ExposureTime", camera.set_exposure_time(c.exposure_us));
        refuse(
            "AcquisitionFrameRate",
            camera.set_frame_rate(c.frame_rate_hz),
        );
        refuse(
            "AcquisitionMode",
            camera.set_acquisition_mode(aravis::AcquisitionMode::Continuous),
        );
        if camera.is_gv_device() {
            let r = if g.packet_size == 0 {
                camera.gv_auto_packet_size()
            } else {
                camera.gv_set_packet_size(g.packet_size as i32)
            };
            refuse("GevSCPSPacketSize", r);
        }
        let exposure_us = camera.exposure_time().unwrap_or(c.exposure_us);
        // What the camera says it runs at (it may round or clamp the rate
        // it was given).
        let frame_rate_hz = camera.frame_rate().unwrap_or(c.frame_rate_hz);
        let lost = Arc::new(AtomicBool::new(false));
        if let Some(device) = camera.device() {
            let flag = Arc::clone(&lost);
            device.connect_control_lost(move |_| flag.store(true, Ordering::Release));
        }
        let stream = camera
            .create_stream()
            .map_err(stream_err("create the stream"))?;
        if let Some(gv) = stream.downcast_ref::<aravis::GvStream>() {
            gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Auto);
            gv.set_packet_resend(if g.packet_resend {
                aravis::GvStreamPacketResend::Always
            } else {
                aravis::GvStreamPacketResend::Never
            });
        }
        let payload = camera
            .payload()
            .map_err(stream_err("read the payload size"))? as usize;
        for _ in 0..g.stream_buffers {
            stream.push_buffer(aravis::Buffer::new_allocate(payload));
        }
        camera
            .start_acquisition()
            .map_err(stream_err("start the acquisition"))?;
        Ok(Self {
            camera,
            stream,
            lost,
            name,
            exposure_ns: (exposure_us * 1e3) as u64,
            frame_rate_hz,
            timestamp: g.timestamp,
            last_wire_id: None,
            frame_count: 0,
            underruns: 0,
            gaps: 0,
            refused,
            gone: false,
        })
    }

    /// What the camera is called here.
    #[must_use]
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The frame rate the camera reports (`AcquisitionFrameRate` read back
    /// after it was set), frames per second.
    #[must_use]
    pub const fn frame_rate_hz(&self) -> f64 {
        self.frame_rate_hz
    }

    /// The exposure time the camera reports, ns.
    #[must_use]
    pub const fn exposure_ns(&self) -> u64 {
        self.exposure_ns
    }

    /// The features the camera refused at start-up, each with its reason.
    #[must_use]
    pub fn refused(&self) -> &[String] {
        &self.refused
    }

    /// Waits up to `wait` for the next frame.
    pub fn next(&mut self, wait: Duration) -> Next {
        if self.lost.load(Ordering::Acquire) {
            return Next::Lost;
        }
        match self.stream.timeout_pop_buffer(wait.as_micros() as u64) {
            None => {
                if self.lost.load(Ordering::Acquire) {
                    Next::Lost
                } else {
                    Next::Nothing
                }
            }
            Some(b) if b.status() == aravis::BufferStatus::Success => Next::Frame(b),
            Some(b) => Next::Incomplete(b),
        }
    }

    /// Frames lost since the last call: gaps in the camera's frame ids and
    /// the stream's underruns.
    pub fn take_dropped(&mut self) -> u64 {
        let (_, _, underruns) = self.stream.statistics();
        let new = underruns.saturating_sub(self.underruns) + self.gaps;
        self.underruns = underruns;
        self.gaps = 0;
        new
    }

    /// Fills `info` from a complete buffer and borrows its pixels; `None`
    /// if the buffer has no image. `info.header` is the caller's.
    pub fn describe<'b>(
        &mut self,
        buffer: &'b aravis::Buffer,
        info: &mut FrameInfo,
    ) -> Option<&'b [u8]> {
        let wire_id = buffer.frame_id();
        // 16-bit ids that skip 0: the step from the last (0 if repeated).
        let step = self
            .last_wire_id
            .map_or(1, |last| (wire_id + 0xffff - last) % 0xffff);
        self.frame_count += step;
        self.gaps += step.saturating_sub(1);
        self.last_wire_id = Some(wire_id);
        let pixel_format = buffer.image_pixel_format().raw();
        let bpp = match pixel_format {
            PIXEL_MONO8 => 1,
            PIXEL_MONO16 => 2,
            _ => 0,
        };
        let (x, y, w, h) = buffer.image_region();
        let (pad_x, _) = buffer.image_padding();
        let end = match self.timestamp {
            Timestamp::Device => buffer.timestamp(),
            Timestamp::Arrival => buffer.system_timestamp(),
        };
        let end_mono = (i128::from(end) - realtime_minus_monotonic()).max(0) as u64;
        info.frame_id = self.frame_count;
        info.exposure_end_ns = end_mono;
        info.exposure_start_ns = end_mono.saturating_sub(self.exposure_ns);
        info.width = w.max(0) as u32;
        info.height = h.max(0) as u32;
        info.pixel_format = pixel_format;
        info.bit_depth = if bpp == 2 { 16 } else { 8 };
        info.stride_bytes = info.width * bpp + pad_x.max(0) as u32;
        info.offset_x = x.max(0) as u32;
        info.offset_y = y.max(0) as u32;
        let mut size = 0usize;
        // SAFETY: `buffer` is a live ArvBuffer owned by this borrow; the
        // returned pointer is its image data of `size` bytes, valid until
        // the buffer is pushed back to the stream, which takes it by value
        // (so not while this slice lives).
        let data = unsafe {
            let p = aravis_sys::arv_buffer_get_image_data(buffer.to_glib_none().0, &raw mut size);
            if p.is_null() || size == 0 {
                return None;
            }
            std::slice::from_raw_parts(p, size)
        };
        Some(data)
    }

    /// Numbers this camera's frames on from `last` (a camera opened again
    /// restarts its own ids; the frames reach-cam publishes keep counting).
    pub fn continue_from(&mut self, last: u64) {
        self.frame_count = last;
    }

    /// Marks the camera gone: it is not asked to stop when dropped (a
    /// device that does not answer would hold the caller for the protocol's
    /// timeouts).
    pub fn mark_gone(&mut self) {
        self.gone = true;
    }

    /// Returns a buffer to the stream's pool.
    pub fn give_back(&self, buffer: aravis::Buffer) {
        self.stream.push_buffer(buffer);
    }
}

impl Drop for GigeCamera {
    fn drop(&mut self) {
        if !self.gone {
            let _ = self.camera.stop_acquisition();
        }
    }
}
