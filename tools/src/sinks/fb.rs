//! The Linux framebuffer sink, `--display fb:/dev/fbN`: the device's memory is mapped once
//! (`mmap`) and every frame is converted straight into it, top-left aligned and cropped to the
//! screen. The pixel format (bits per pixel, the red/green/blue bit fields) and the visible
//! page come from the device (`FBIOGET_VSCREENINFO`), the row stride from
//! `FBIOGET_FSCREENINFO`.
//!
//! For tests and for boards without a console, any file can stand in for the device with the
//! format given explicitly: `fb:FILE?format=FMT&size=WxH`, with FMT one of `rgb565`,
//! `xrgb8888`, `xbgr8888`, `rgb888` (bytes B, G, R) or `bgr888` (bytes R, G, B); the file is
//! created (or grown) to `W * H * bytes per pixel` and mapped the same way. Nothing is
//! allocated per frame.

use std::fs::{File, OpenOptions};
use std::os::fd::AsRawFd;
use std::path::PathBuf;

use super::{check_len, Sink};
use crate::error::CmdError;

/// `ioctl` request numbers of `<linux/fb.h>`.
const FBIOGET_VSCREENINFO: libc::c_ulong = 0x4600;
const FBIOGET_FSCREENINFO: libc::c_ulong = 0x4602;

/// Largest screen side accepted for a file stand-in: 16384 covers 8K displays, more is a typo.
const MAX_SIDE: usize = 16384;

/// `struct fb_bitfield`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
struct FbBitfield {
    offset: u32,
    length: u32,
    msb_right: u32,
}

/// `struct fb_var_screeninfo`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
struct FbVarScreeninfo {
    xres: u32,
    yres: u32,
    xres_virtual: u32,
    yres_virtual: u32,
    xoffset: u32,
    yoffset: u32,
    bits_per_pixel: u32,
    grayscale: u32,
    red: FbBitfield,
    green: FbBitfield,
    blue: FbBitfield,
    transp: FbBitfield,
    nonstd: u32,
    activate: u32,
    height: u32,
    width: u32,
    accel_flags: u32,
    pixclock: u32,
    left_margin: u32,
    right_margin: u32,
    upper_margin: u32,
    lower_margin: u32,
    hsync_len: u32,
    vsync_len: u32,
    sync: u32,
    vmode: u32,
    rotate: u32,
    colorspace: u32,
    reserved: [u32; 4],
}

/// `struct fb_fix_screeninfo`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct FbFixScreeninfo {
    id: [u8; 16],
    smem_start: libc::c_ulong,
    smem_len: u32,
    kind: u32,
    type_aux: u32,
    visual: u32,
    xpanstep: u16,
    ypanstep: u16,
    ywrapstep: u16,
    line_length: u32,
    mmio_start: libc::c_ulong,
    mmio_len: u32,
    accel: u32,
    capabilities: u16,
    reserved: [u16; 2],
}

/// Where each colour goes in a pixel: bytes per pixel and (offset, length) of each field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelLayout {
    pub bytes: usize,
    pub red: (u32, u32),
    pub green: (u32, u32),
    pub blue: (u32, u32),
}

impl PixelLayout {
    /// A named format of the file stand-in.
    pub fn named(name: &str) -> Option<PixelLayout> {
        let l = |bytes, r, g, b| PixelLayout {
            bytes,
            red: r,
            green: g,
            blue: b,
        };
        Some(match name {
            "rgb565" => l(2, (11, 5), (5, 6), (0, 5)),
            "xrgb8888" => l(4, (16, 8), (8, 8), (0, 8)),
            "xbgr8888" => l(4, (0, 8), (8, 8), (16, 8)),
            "rgb888" => l(3, (16, 8), (8, 8), (0, 8)),
            "bgr888" => l(3, (0, 8), (8, 8), (16, 8)),
            _ => return None,
        })
    }

    fn check(&self) -> Result<(), String> {
        if !(1..=4).contains(&self.bytes) {
            return Err(format!(
                "{} bits per pixel; expected 8 to 32",
                self.bytes * 8
            ));
        }
        for (name, (off, len)) in [
            ("red", self.red),
            ("green", self.green),
            ("blue", self.blue),
        ] {
            if len == 0 || len > 8 || off + len > 8 * self.bytes as u32 {
                return Err(format!(
                    "{name} field at bit {off}, {len} bits: not a true-colour field of a \
                     {}-bit pixel",
                    self.bytes * 8
                ));
            }
        }
        Ok(())
    }

    /// The pixel value of an 8-bit colour (the top bits of each channel).
    #[inline]
    pub fn pack(&self, r: u8, g: u8, b: u8) -> u32 {
        let f = |v: u8, (off, len): (u32, u32)| (u32::from(v) >> (8 - len)) << off;
        f(r, self.red) | f(g, self.green) | f(b, self.blue)
    }
}

/// A parsed `fb:` spec.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FbSpec {
    pub path: PathBuf,
    /// For a file stand-in: its layout and size.
    pub file: Option<(PixelLayout, usize, usize)>,
}

impl FbSpec {
    /// Parses what follows `fb:`: `/dev/fbN` or `FILE?format=FMT&size=WxH`.
    pub fn parse(rest: &str) -> Result<FbSpec, String> {
        let (path, query) = match rest.split_once('?') {
            Some((p, q)) => (p, Some(q)),
            None => (rest, None),
        };
        if path.is_empty() {
            return Err("fb: needs a device (fb:/dev/fb0) or FILE?format=FMT&size=WxH".into());
        }
        let Some(query) = query else {
            return Ok(FbSpec {
                path: PathBuf::from(path),
                file: None,
            });
        };
        let (mut format, mut size) = (None, None);
        for pair in query.split('&') {
            match pair.split_once('=') {
                Some(("format", f)) => {
                    format = Some(PixelLayout::named(f).ok_or_else(|| {
                        format!("format={f}: expected rgb565, xrgb8888, xbgr8888, rgb888 or bgr888")
                    })?)
                }
                Some(("size", s)) => {
                    let bad = || format!("size={s}: expected WxH, e.g. 800x480");
                    let (w, h) = s.split_once('x').ok_or_else(bad)?;
                    let w: usize = w.parse().map_err(|_| bad())?;
                    let h: usize = h.parse().map_err(|_| bad())?;
                    if !(1..=MAX_SIDE).contains(&w) || !(1..=MAX_SIDE).contains(&h) {
                        return Err(format!("size={s}: each side from 1 to {MAX_SIDE}"));
                    }
                    size = Some((w, h));
                }
                _ => {
                    return Err(format!(
                        "{pair:?}: expected format=FMT and size=WxH after the '?'"
                    ))
                }
            }
        }
        match (format, size) {
            (Some(f), Some((w, h))) => Ok(FbSpec {
                path: PathBuf::from(path),
                file: Some((f, w, h)),
            }),
            _ => Err("a file stand-in needs both format=FMT and size=WxH".into()),
        }
    }
}

/// The framebuffer sink. See the module docs.
pub struct FbSink {
    name: String,
    _file: File,
    map: *mut u8,
    map_len: usize,
    /// Byte offset of the visible page's first pixel.
    origin: usize,
    stride: usize,
    screen_w: usize,
    screen_h: usize,
    layout: PixelLayout,
    width: usize,
    height: usize,
    frames: u64,
    is_device: bool,
}

// SAFETY: the mapping is owned by this sink alone (no other reference to it is handed out),
// so moving the sink to another thread moves sole access with it.
unsafe impl Send for FbSink {}

impl FbSink {
    /// Opens and maps the device or file for frames of `width x height`.
    pub fn open(spec: &FbSpec, width: usize, height: usize) -> Result<FbSink, CmdError> {
        let name = spec.path.display().to_string();
        let usage = |m: String| CmdError::Usage(format!("{name}: {m}"));
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(spec.file.is_some())
            .truncate(false)
            .open(&spec.path)
            .map_err(|e| usage(format!("cannot open the framebuffer: {e}")))?;
        let fd = file.as_raw_fd();
        let (layout, origin, stride, sw, sh, map_len) = match spec.file {
            Some((layout, w, h)) => {
                let stride = w * layout.bytes;
                let len = stride * h;
                let have = file.metadata().map(|m| m.len()).unwrap_or(0);
                if have < len as u64 {
                    file.set_len(len as u64)
                        .map_err(|e| usage(format!("cannot size the file: {e}")))?;
                }
                (layout, 0, stride, w, h, len)
            }
            None => {
                let mut var = FbVarScreeninfo::default();
                // SAFETY: FBIOGET_VSCREENINFO fills a `struct fb_var_screeninfo`, which
                // `FbVarScreeninfo` mirrors field for field.
                let rc = unsafe { libc::ioctl(fd, FBIOGET_VSCREENINFO as _, &mut var) };
                if rc != 0 {
                    return Err(usage(format!(
                        "not a framebuffer device (FBIOGET_VSCREENINFO: {}); for a plain file \
                         give fb:FILE?format=FMT&size=WxH",
                        std::io::Error::last_os_error()
                    )));
                }
                // SAFETY: as above, for `struct fb_fix_screeninfo`; all-zero is a valid value.
                let mut fix: FbFixScreeninfo = unsafe { std::mem::zeroed() };
                let rc = unsafe { libc::ioctl(fd, FBIOGET_FSCREENINFO as _, &mut fix) };
                if rc != 0 {
                    return Err(usage(format!(
                        "FBIOGET_FSCREENINFO: {}",
                        std::io::Error::last_os_error()
                    )));
                }
                if var.bits_per_pixel % 8 != 0 {
                    return Err(usage(format!(
                        "{} bits per pixel: only whole-byte pixels are supported",
                        var.bits_per_pixel
                    )));
                }
                let bytes = (var.bits_per_pixel / 8) as usize;
                let f = |b: FbBitfield| (b.offset, b.length);
                let layout = PixelLayout {
                    bytes,
                    red: f(var.red),
                    green: f(var.green),
                    blue: f(var.blue),
                };
                let stride = fix.line_length as usize;
                let origin = var.yoffset as usize * stride + var.xoffset as usize * bytes;
                let len =
                    (fix.smem_len as usize).max(stride * var.yres_virtual.max(var.yres) as usize);
                (
                    layout,
                    origin,
                    stride,
                    var.xres as usize,
                    var.yres as usize,
                    len,
                )
            }
        };
        layout
            .check()
            .map_err(|m| usage(format!("pixel format: {m}")))?;
        if sw * layout.bytes > stride || origin + stride * sh > map_len || map_len == 0 {
            return Err(usage(format!(
                "screen {sw}x{sh} with a stride of {stride} bytes does not fit the \
                 {map_len}-byte framebuffer"
            )));
        }
        // SAFETY: a shared read-write mapping of `map_len` bytes of an fd opened read-write;
        // the result is checked against MAP_FAILED and unmapped in Drop.
        let map = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                map_len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            )
        };
        if map == libc::MAP_FAILED {
            return Err(CmdError::Runtime(format!(
                "{name}: cannot map the framebuffer: {}",
                std::io::Error::last_os_error()
            )));
        }
        Ok(FbSink {
            name,
            _file: file,
            map: map.cast(),
            map_len,
            origin,
            stride,
            screen_w: sw,
            screen_h: sh,
            layout,
            width,
            height,
            frames: 0,
            is_device: spec.file.is_none(),
        })
    }

    fn memory(&mut self) -> &mut [u8] {
        // SAFETY: `map` is a live mapping of `map_len` bytes owned by this sink; the `&mut self`
        // borrow makes this the only reference.
        unsafe { std::slice::from_raw_parts_mut(self.map, self.map_len) }
    }
}

impl mesopic_platform::ErrorType for FbSink {
    type Error = CmdError;
}

impl Sink for FbSink {
    fn write(&mut self, rgb: &[u8]) -> Result<(), CmdError> {
        check_len(rgb, self.width, self.height)?;
        let (w, h) = (
            self.width.min(self.screen_w),
            self.height.min(self.screen_h),
        );
        let (stride, origin, layout, src_w) = (self.stride, self.origin, self.layout, self.width);
        let bytes = layout.bytes;
        let mem = self.memory();
        for y in 0..h {
            let src = &rgb[3 * y * src_w..3 * (y * src_w + w)];
            let dst = &mut mem[origin + y * stride..origin + y * stride + w * bytes];
            for (px, out) in src.chunks_exact(3).zip(dst.chunks_exact_mut(bytes)) {
                let v = layout.pack(px[0], px[1], px[2]).to_le_bytes();
                out.copy_from_slice(&v[..bytes]);
            }
        }
        self.frames += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), CmdError> {
        if self.is_device {
            return Ok(());
        }
        // SAFETY: syncs the live mapping owned by this sink.
        let rc = unsafe { libc::msync(self.map.cast(), self.map_len, libc::MS_SYNC) };
        if rc != 0 {
            return Err(CmdError::Runtime(format!(
                "{}: cannot write: {}",
                self.name,
                std::io::Error::last_os_error()
            )));
        }
        Ok(())
    }

    fn frames(&self) -> u64 {
        self.frames
    }
}

impl Drop for FbSink {
    fn drop(&mut self) {
        // SAFETY: unmaps the mapping made in `open`, exactly once.
        unsafe {
            libc::munmap(self.map.cast(), self.map_len);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ioctl_structs_have_the_kernels_sizes() {
        // <linux/fb.h>: 40 u32 fields; 16 id bytes, two unsigned longs and 44 more bytes.
        assert_eq!(std::mem::size_of::<FbVarScreeninfo>(), 160);
        let long = std::mem::size_of::<libc::c_ulong>();
        let fix = if long == 8 { 80 } else { 68 };
        assert_eq!(std::mem::size_of::<FbFixScreeninfo>(), fix);
    }

    #[test]
    fn layouts_pack_known_answers() {
        let l = PixelLayout::named("rgb565").unwrap();
        assert_eq!(l.pack(255, 0, 0), 0xF800);
        assert_eq!(l.pack(0, 255, 0), 0x07E0);
        assert_eq!(l.pack(0, 0, 255), 0x001F);
        // 0x80 >> 3 = 16 red, 0x80 >> 2 = 32 green, 0x80 >> 3 = 16 blue.
        assert_eq!(l.pack(0x80, 0x80, 0x80), (16 << 11) | (32 << 5) | 16);
        let x = PixelLayout::named("xrgb8888").unwrap();
        assert_eq!(x.pack(1, 2, 3), 0x0001_0203);
        let b = PixelLayout::named("xbgr8888").unwrap();
        assert_eq!(b.pack(1, 2, 3), 0x0003_0201);
        assert!(PixelLayout::named("yuyv").is_none());
    }

    #[test]
    fn a_file_framebuffer_holds_the_frame_top_left_cropped() {
        let d = crate::scratch::scratch_dir("fb");
        let f = d.join("fb.raw");
        let _ = std::fs::remove_file(&f);
        // A 3x2 screen, a 4x1 frame: red, green, blue, white; the white column is cropped.
        let spec = FbSpec::parse(&format!("{}?format=rgb565&size=3x2", f.display())).unwrap();
        let mut s = FbSink::open(&spec, 4, 1).unwrap();
        s.write(&[255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255])
            .unwrap();
        s.finish().unwrap();
        assert_eq!(s.frames(), 1);
        drop(s);
        let bytes = std::fs::read(&f).unwrap();
        assert_eq!(
            bytes,
            [0x00, 0xF8, 0xE0, 0x07, 0x1F, 0x00, 0, 0, 0, 0, 0, 0],
            "row 0: red, green, blue (little-endian); row 1 untouched"
        );
        // 24-bit bgr888: bytes R, G, B.
        let spec = FbSpec::parse(&format!("{}?size=1x1&format=bgr888", f.display())).unwrap();
        let mut s = FbSink::open(&spec, 1, 1).unwrap();
        s.write(&[10, 20, 30]).unwrap();
        s.finish().unwrap();
        drop(s);
        assert_eq!(&std::fs::read(&f).unwrap()[..3], [10, 20, 30]);
    }

    #[test]
    fn bad_specs_and_non_devices_are_usage_errors() {
        for bad in [
            "",
            "x?format=rgb565",
            "x?size=2x2",
            "x?format=nv12&size=2x2",
            "x?format=rgb565&size=0x2",
            "x?depth=16",
        ] {
            assert!(FbSpec::parse(bad).is_err(), "{bad}");
        }
        // A regular file is not a framebuffer device: FBIOGET_VSCREENINFO fails.
        let f = std::env::temp_dir().join(format!("mesopic-fb-plain-{}", std::process::id()));
        std::fs::write(&f, [0u8; 64]).unwrap();
        let spec = FbSpec::parse(&f.display().to_string()).unwrap();
        let e = FbSink::open(&spec, 2, 2).err().unwrap();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("not a framebuffer device"), "{e}");
        let _ = std::fs::remove_file(&f);
        let spec = FbSpec::parse("/dev/fb-none-here").unwrap();
        assert!(FbSink::open(&spec, 2, 2).is_err());
    }
}
