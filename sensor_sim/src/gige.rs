//! `reach-sim --camera gige`: the emulator's rendered frames served by a
//! GigE Vision device, Aravis's fake GigE camera (`GvFakeCamera`), on the
//! address given. A client sees a real GigE Vision camera: GVCP discovery
//! and register access through its GenICam description (`Width`, `Height`,
//! `OffsetX/Y`, `PixelFormat`, `ExposureTimeAbs`, `AcquisitionFrameRate`),
//! GVSP streaming with packet resend. Only the photons are synthetic: the
//! device's fill callback renders the frame (`crate::camera::FrameRenderer`)
//! at the camera pose of that moment, in the region and pixel format the
//! client set, and stamps it with the device clock.
//!
//! The device clock is CLOCK_REALTIME in ns (the fake camera's timestamp
//! tick is 1 GHz), as a PTP-synchronised camera's is: the stamp is the end of
//! the exposure (read-out), and the exposure is the `ExposureTimeAbs` the
//! client set.
//!
//! Frames are paced by the device (its `AcquisitionFrameRate`), not by the
//! emulator's loop, which runs the robot in real time meanwhile; the
//! callback takes the newest pose under a mutex. The callback runs on the
//! device's own thread, never on the loop's.

// The fill pattern is a C callback with a raw user-data pointer, and the
// buffer's pixels are reached through aravis-sys: each use is commented.
#![allow(unsafe_code)]

use aravis::glib::translate::ToGlibPtr;
use ipc_types::frame::{PIXEL_MONO8, PIXEL_MONO16};
use nalgebra::{UnitQuaternion, Vector3};
use reach_sim::camera::FrameRenderer;
use reach_sim::scenario::World;
use std::ffi::c_void;
use std::sync::{Arc, Mutex};

/// The camera pose the next frame is rendered at.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    /// R_WC.
    pub orientation: UnitQuaternion<f64>,
    /// Camera centre in the world, m.
    pub position: Vector3<f64>,
}

/// What the device's thread renders with.
struct Fill {
    world: World,
    pose: Arc<Mutex<Pose>>,
    state: Mutex<FillState>,
}

struct FillState {
    renderer: FrameRenderer,
    /// One full frame in the renderer's own format.
    scratch: Vec<u8>,
    /// Frames filled, and frames asked for in a format it cannot serve.
    filled: u64,
    unsupported: u64,
}

/// The running GigE Vision device; stops streaming when dropped.
pub struct GigeDevice {
    camera: Option<aravis::GvFakeCamera>,
    fill: *mut Fill,
}

impl std::fmt::Debug for GigeDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GigeDevice").finish_non_exhaustive()
    }
}

/// CLOCK_REALTIME, ns: the device clock.
fn realtime_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Realtime);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

impl GigeDevice {
    /// Starts the device on `address` (an interface's IP address, e.g.
    /// 127.0.0.1, or its name) with serial number `serial`, rendering
    /// `world` at `pose`.
    pub fn start(
        address: &str,
        serial: &str,
        world: World,
        renderer: FrameRenderer,
        pose: Arc<Mutex<Pose>>,
    ) -> anyhow::Result<Self> {
        let scratch = vec![0; renderer.data_bytes()];
        let fill = Box::into_raw(Box::new(Fill {
            world,
            pose,
            state: Mutex::new(FillState {
                renderer,
                scratch,
                filled: 0,
                unsupported: 0,
            }),
        }));
        let camera = aravis::GvFakeCamera::new(Some(address), Some(serial));
        let device = Self {
            camera: Some(camera),
            fill,
        };
        let camera = device.camera.as_ref().expect("set above");
        let Some(fake) = camera.fake_camera() else {
            anyhow::bail!("the GigE Vision device on {address} has no fake camera");
        };
        // SAFETY: `fake` is a live ArvFakeCamera; `fill` stays valid until
        // `Drop` has stopped the device (the camera is dropped first), and
        // the callback only reads it through shared references and mutexes.
        unsafe {
            aravis_sys::arv_fake_camera_set_fill_pattern(
                fake.to_glib_none().0,
                Some(fill_pattern),
                fill.cast::<c_void>(),
            );
        }
        if !camera.is_running() {
            anyhow::bail!(
                "the GigE Vision device could not start on {address} (is the address an interface of this host?)"
            );
        }
        Ok(device)
    }

    /// Frames filled so far, and frames asked for in an unsupported format.
    pub fn frames(&self) -> (u64, u64) {
        // SAFETY: `fill` lives as long as `self`.
        let fill = unsafe { &*self.fill };
        fill.state
            .lock()
            .map_or((0, 0), |s| (s.filled, s.unsupported))
    }
}

impl Drop for GigeDevice {
    fn drop(&mut self) {
        // The device's thread is joined when the camera is finalised; only
        // then is the fill context free to go.
        drop(self.camera.take());
        // SAFETY: created by Box::into_raw in `start`, no longer reachable.
        drop(unsafe { Box::from_raw(self.fill) });
    }
}

/// Aravis's fill pattern: renders into the GigE buffer the device sends.
unsafe extern "C" fn fill_pattern(
    buffer: *mut aravis_sys::ArvBuffer,
    data: *mut c_void,
    _exposure_time_us: u32,
    _gain: u32,
    pixel_format: aravis_sys::ArvPixelFormat,
) {
    // SAFETY: `data` is the `Fill` registered in `GigeDevice::start`, alive
    // while the device runs.
    let fill = unsafe { &*data.cast::<Fill>() };
    let Ok(mut state) = fill.state.lock() else {
        return;
    };
    let out_bpp = match pixel_format {
        PIXEL_MONO8 => 1,
        PIXEL_MONO16 => 2,
        _ => {
            state.unsupported += 1;
            return;
        }
    };
    let pose = match fill.pose.lock() {
        Ok(p) => *p,
        Err(_) => return,
    };
    // SAFETY: `buffer` is the live buffer the device is filling; its image
    // geometry was set from the device registers before this call.
    let (width, height, x0, y0) = unsafe {
        (
            aravis_sys::arv_buffer_get_image_width(buffer).max(0) as usize,
            aravis_sys::arv_buffer_get_image_height(buffer).max(0) as usize,
            aravis_sys::arv_buffer_get_image_x(buffer).max(0) as usize,
            aravis_sys::arv_buffer_get_image_y(buffer).max(0) as usize,
        )
    };
    let mut size = 0usize;
    // SAFETY: as above; the pointer is the buffer's data, whose allocation
    // the device checked against width × height × bytes per pixel (its
    // payload) before calling (inside this call the reported size is 0).
    let ptr = unsafe { aravis_sys::arv_buffer_get_data(buffer, &raw mut size) };
    if ptr.is_null() {
        return;
    }
    // SAFETY: see above: the allocation holds the payload.
    let out = unsafe { std::slice::from_raw_parts_mut(ptr, width * height * out_bpp) };
    let FillState {
        renderer, scratch, ..
    } = &mut *state;
    renderer.render(&fill.world, &pose.orientation, &pose.position, scratch);
    let info = {
        let mut i = ipc_types::frame::FrameInfo::default();
        renderer.describe(&mut i);
        i
    };
    copy_region(
        scratch,
        (info.width as usize, info.height as usize),
        info.bit_depth,
        (x0, y0, width, height),
        out,
        out_bpp,
    );
    // SAFETY: `buffer` is live; the device sends this stamp in the leader.
    unsafe { aravis_sys::arv_buffer_set_timestamp(buffer, realtime_ns()) };
    state.filled += 1;
}

/// Copies the region (x0, y0, width, height) of a rendered frame (`size`,
/// `bit_depth` significant bits, 1 or 2 bytes per pixel) into `out`, in
/// `out_bpp` bytes per pixel (16-bit output is scaled to full scale);
/// pixels outside the rendered frame are 0.
fn copy_region(
    frame: &[u8],
    size: (usize, usize),
    bit_depth: u32,
    region: (usize, usize, usize, usize),
    out: &mut [u8],
    out_bpp: usize,
) {
    let (fw, fh) = size;
    let (x0, y0, w, h) = region;
    let in_bpp = if bit_depth > 8 { 2 } else { 1 };
    out.fill(0);
    for r in 0..h {
        let y = y0 + r;
        if y >= fh {
            break;
        }
        for c in 0..w {
            let x = x0 + c;
            if x >= fw {
                break;
            }
            let i = (y * fw + x) * in_bpp;
            // The rendered value, as a fraction of full scale in 16 bits.
            let v16 = if in_bpp == 1 {
                u32::from(frame[i]) << 8
            } else {
                u32::from(u16::from_le_bytes([frame[i], frame[i + 1]])) << (16 - bit_depth)
            };
            let o = (r * w + c) * out_bpp;
            if out_bpp == 1 {
                out[o] = (v16 >> 8) as u8;
            } else {
                out[o..o + 2].copy_from_slice(&(v16 as u16).to_le_bytes());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::copy_region;

    #[test]
    fn a_region_is_cut_and_converted() {
        // 4 × 2 Mono8 frame.
        let frame = [0u8, 10, 20, 30, 40, 50, 60, 70];
        let mut out = [0u8; 4];
        copy_region(&frame, (4, 2), 8, (1, 0, 2, 2), &mut out, 1);
        assert_eq!(out, [10, 20, 50, 60]);
        let mut out16 = [0u8; 8];
        copy_region(&frame, (4, 2), 8, (1, 0, 2, 2), &mut out16, 2);
        assert_eq!(u16::from_le_bytes([out16[0], out16[1]]), 10 << 8);
        // Outside the frame: black.
        let mut wide = [9u8; 6];
        copy_region(&frame, (4, 2), 8, (3, 1, 3, 2), &mut wide, 1);
        assert_eq!(wide, [70, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn twelve_bit_frames_scale_to_sixteen_and_eight_bits() {
        let frame = 4095u16.to_le_bytes();
        let mut out16 = [0u8; 2];
        copy_region(&frame, (1, 1), 12, (0, 0, 1, 1), &mut out16, 2);
        assert_eq!(u16::from_le_bytes(out16), 0xfff0);
        let mut out8 = [0u8; 1];
        copy_region(&frame, (1, 1), 12, (0, 0, 1, 1), &mut out8, 1);
        assert_eq!(out8, [255]);
    }
}
