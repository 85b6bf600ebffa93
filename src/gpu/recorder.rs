//! The recorder: every buffer, the pending command list, the uniform and bind-group caches, and
//! encoding, submitting and reading back.
//!
//! Op calls only *record*: each appends a dispatch (or a buffer copy) to the pending command list,
//! and [`Recorder::read`] encodes the whole list into one command encoder, submits it once and maps
//! the requested bytes back. Per-dispatch parameters live in small uniform buffers created on first
//! use and cached by their bytes, and bind groups are cached by their buffers, so in steady state a
//! chunk allocates nothing and writes only its inputs. (A command list rather than a live encoder
//! lets consecutive dispatches share one compute pass without borrowing the encoder across calls.)
//!
//! `queue.write_buffer` data lands before the next submission runs, so [`Recorder::write`] first
//! submits whatever is pending: recorded work never sees data written after it was recorded.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use super::device::Device;
use super::kernels::Kernel;
use super::params::KernelParams;
use crate::error::{Error, Result};

enum Cmd {
    Dispatch { pipeline: wgpu::ComputePipeline, bind_group: wgpu::BindGroup, groups: [u32; 3] },
    Copy { src: usize, src_off: u64, dst: usize, dst_off: u64, size: u64 },
}

/// Buffer sizes are padded so that every binding holds at least one vec4.
fn padded(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(16) * 16
}

pub struct Recorder {
    pub dev: Device,
    /// Every buffer: tensors, weight matrices, uniforms, the dummy binding.
    bufs: Vec<wgpu::Buffer>,
    params: HashMap<Vec<u8>, usize>,
    /// Keyed by the kernel (auto-derived layouts belong to one pipeline) and its buffers.
    bind_groups: HashMap<(Kernel, Vec<usize>), wgpu::BindGroup>,
    cmds: Vec<Cmd>,
    staging: Option<(wgpu::Buffer, u64)>,
    /// A 16-byte storage buffer bound where a kernel's optional input is absent.
    pub dummy: usize,
}

impl Recorder {
    pub fn new(dev: Device) -> Recorder {
        let dummy = dev.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dummy"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        Recorder {
            dev,
            bufs: vec![dummy],
            params: HashMap::new(),
            bind_groups: HashMap::new(),
            cmds: Vec::new(),
            staging: None,
            dummy: 0,
        }
    }

    /// (buffers, bind groups) created so far: a steady-state chunk must not grow either.
    pub fn resource_counts(&self) -> (usize, usize) {
        (self.bufs.len(), self.bind_groups.len())
    }

    pub fn new_buffer(&mut self, bytes: u64, usage: wgpu::BufferUsages, label: &str) -> Result<usize> {
        let limits = &self.dev.limits;
        if bytes > limits.max_buffer_size {
            return Err(Error::Gpu(format!(
                "{label} needs a {bytes}-byte buffer, more than the adapter's {} bytes",
                limits.max_buffer_size
            )));
        }
        let device = &self.dev.device;
        let (buf, err) = self.dev.scoped(|| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: padded(bytes),
                usage,
                mapped_at_creation: false,
            })
        });
        if let Some(e) = err {
            return Err(Error::Gpu(format!("allocating {label} ({bytes} bytes): {e}")));
        }
        self.bufs.push(buf);
        Ok(self.bufs.len() - 1)
    }

    /// A read-only storage buffer holding `bytes` (one weight matrix).
    pub fn upload_matrix(&mut self, bytes: &[u8]) -> Result<usize> {
        let size = padded(bytes.len() as u64);
        let max = self.dev.limits.max_storage_buffer_binding_size;
        if size > max {
            return Err(Error::Gpu(format!(
                "a {size}-byte weight matrix exceeds the adapter's {max}-byte storage binding"
            )));
        }
        let device = &self.dev.device;
        let (buf, err) = self.dev.scoped(|| {
            let buf = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("weights"),
                size,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: true,
            });
            if let Ok(mut view) = buf.slice(..bytes.len() as u64).get_mapped_range_mut() {
                view.copy_from_slice(bytes);
            }
            buf.unmap();
            buf
        });
        if let Some(e) = err {
            return Err(Error::Gpu(format!("uploading weights: {e}")));
        }
        self.bufs.push(buf);
        Ok(self.bufs.len() - 1)
    }

    /// The uniform buffer holding `p`, created on first use (cached by its bytes).
    pub fn param<P: KernelParams>(&mut self, p: &P) -> usize {
        let bytes = bytemuck::bytes_of(p);
        if let Some(&i) = self.params.get(bytes) {
            return i;
        }
        let device = &self.dev.device;
        let (buf, err) = self.dev.scoped(|| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: bytes,
                usage: wgpu::BufferUsages::UNIFORM,
            })
        });
        if let Some(e) = err {
            self.dev.fail(format!("creating a parameter buffer: {e}"));
        }
        self.bufs.push(buf);
        let i = self.bufs.len() - 1;
        self.params.insert(bytes.to_vec(), i);
        i
    }

    /// Records one dispatch of `kernel`: its parameters at binding 0, `bufs` at bindings 1, 2, ….
    pub fn dispatch<P: KernelParams>(
        &mut self,
        kernel: Kernel,
        pipeline: &wgpu::ComputePipeline,
        params: &P,
        bufs: &[usize],
        groups: [u32; 3],
    ) {
        let mut key_bufs = Vec::with_capacity(bufs.len() + 1);
        key_bufs.push(self.param(params));
        key_bufs.extend_from_slice(bufs);
        let key = (kernel, key_bufs);
        let bind_group = match self.bind_groups.get(&key) {
            Some(bg) => bg.clone(),
            None => {
                let layout = pipeline.get_bind_group_layout(0);
                let list: Vec<wgpu::BindGroupEntry> = key
                    .1
                    .iter()
                    .enumerate()
                    .map(|(binding, &b)| wgpu::BindGroupEntry {
                        binding: binding as u32,
                        resource: self.bufs[b].as_entire_binding(),
                    })
                    .collect();
                let device = &self.dev.device;
                let (bg, err) = self.dev.scoped(|| {
                    device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: None,
                        layout: &layout,
                        entries: &list,
                    })
                });
                if let Some(e) = err {
                    self.dev.fail(format!("creating a bind group for {kernel:?}: {e}"));
                }
                self.bind_groups.insert(key, bg.clone());
                bg
            }
        };
        self.cmds.push(Cmd::Dispatch { pipeline: pipeline.clone(), bind_group, groups });
    }

    /// Records a buffer-to-buffer copy (distinct buffers; offsets and size in bytes).
    pub fn copy(&mut self, src: usize, src_off: u64, dst: usize, dst_off: u64, size: u64) {
        self.cmds.push(Cmd::Copy { src, src_off, dst, dst_off, size });
    }

    /// Encodes the pending commands (consecutive dispatches share one compute pass).
    fn encode(&mut self) -> wgpu::CommandEncoder {
        let mut enc =
            self.dev.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("chunk") });
        let cmds = std::mem::take(&mut self.cmds);
        let mut i = 0;
        while i < cmds.len() {
            match &cmds[i] {
                Cmd::Copy { src, src_off, dst, dst_off, size } => {
                    enc.copy_buffer_to_buffer(&self.bufs[*src], *src_off, &self.bufs[*dst], *dst_off, *size);
                    i += 1;
                }
                Cmd::Dispatch { .. } => {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes: None,
                    });
                    while let Some(Cmd::Dispatch { pipeline, bind_group, groups }) = cmds.get(i) {
                        pass.set_pipeline(pipeline);
                        pass.set_bind_group(0, bind_group, &[]);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                    }
                }
            }
        }
        enc
    }

    /// Submits whatever is pending.
    pub fn flush(&mut self) -> Result<()> {
        if self.cmds.is_empty() {
            return Ok(());
        }
        let device = self.dev.device.clone();
        let (_, err) = super::device::scoped(&device, || {
            let enc = self.encode();
            self.dev.queue.submit([enc.finish()]);
        });
        if let Some(e) = err {
            self.dev.fail(format!("submitting: {e}"));
        }
        self.dev.check()
    }

    /// Writes `data` at the start of buffer `buf`, after submitting what was recorded before.
    pub fn write(&mut self, buf: usize, data: &[u8]) -> Result<()> {
        // Queue writes land before the next submission: recorded work must not see this data.
        self.flush()?;
        self.dev.queue.write_buffer(&self.bufs[buf], 0, data);
        self.dev.check()
    }

    /// Submits everything pending and returns the first `size` bytes of buffer `src` as f32s.
    pub fn read(&mut self, src: usize, size: u64) -> Result<Vec<f32>> {
        if size == 0 {
            self.flush()?;
            return Ok(Vec::new());
        }
        if self.staging.as_ref().is_none_or(|(_, s)| *s < size) {
            let device = &self.dev.device;
            let (buf, err) = self.dev.scoped(|| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("staging"),
                    size: padded(size),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            });
            if let Some(e) = err {
                return Err(Error::Gpu(format!("allocating the read-back buffer: {e}")));
            }
            self.staging = Some((buf, padded(size)));
        }
        let staging = self.staging.as_ref().unwrap().0.clone();
        let device = self.dev.device.clone();
        let (_, err) = super::device::scoped(&device, || {
            let mut enc = self.encode();
            enc.copy_buffer_to_buffer(&self.bufs[src], 0, &staging, 0, size);
            self.dev.queue.submit([enc.finish()]);
        });
        if let Some(e) = err {
            self.dev.fail(format!("submitting: {e}"));
        }
        self.dev.check()?;
        let slice = staging.slice(..size);
        let mapped = Arc::new(Mutex::new(None));
        let m = mapped.clone();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            *m.lock().unwrap() = Some(r);
        });
        self.dev
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the GPU: {e}")))?;
        self.dev.check()?;
        match mapped.lock().unwrap().take() {
            Some(Ok(())) => {}
            Some(Err(e)) => return Err(Error::Gpu(format!("reading results back: {e}"))),
            None => return Err(Error::Gpu("reading results back: the map never completed".into())),
        }
        let out = {
            let view =
                slice.get_mapped_range().map_err(|e| Error::Gpu(format!("reading results back: {e}")))?;
            bytemuck::cast_slice::<u8, f32>(&view).to_vec()
        };
        staging.unmap();
        Ok(out)
    }
}
