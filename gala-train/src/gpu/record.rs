//! Command recording: many dispatches in one command buffer, a barrier between dependent
//! commands, timestamps, one submission and a wait.

use ash::vk;
use bytemuck::Pod;

use super::buffer::{Binding, Buffer};
use super::context::Context;
use super::kernel::Kernel;
use crate::{Error, Result};

const MAX_QUERIES: u32 = 256;

/// Timestamps of one submission: `(label, milliseconds since the first timestamp)`.
#[derive(Clone, Debug, Default)]
pub struct Timings {
    /// Labels and times in recording order.
    pub marks: Vec<(String, f64)>,
}

impl Timings {
    /// Milliseconds between the marks labelled `from` and `to`, if both exist.
    pub fn between(&self, from: &str, to: &str) -> Option<f64> {
        let a = self.marks.iter().find(|m| m.0 == from)?.1;
        let b = self.marks.iter().find(|m| m.0 == to)?.1;
        Some(b - a)
    }
    /// Milliseconds from the first to the last mark.
    pub fn total(&self) -> f64 {
        match (self.marks.first(), self.marks.last()) {
            (Some(a), Some(b)) => b.1 - a.1,
            _ => 0.0,
        }
    }
}

/// A command buffer being recorded. Every command after the first is preceded by a
/// global memory barrier (compute/transfer writes → reads and writes), so commands run in
/// recording order as far as memory is concerned; call [`Recorder::submit_wait`] to run.
///
/// `'a` ties every bound buffer to the recorder, so nothing is freed while recorded.
pub struct Recorder<'a> {
    ctx: &'a Context,
    pool: vk::CommandPool,
    cb: vk::CommandBuffer,
    queries: Option<vk::QueryPool>,
    labels: Vec<String>,
    pending: bool,
    trace: bool,
}

/// `GALA_GPU_TRACE=1`: every dispatch, copy and fill is followed by a timestamp named after
/// it and each submission prints its per-command device milliseconds to stderr (profiling;
/// the timestamps serialise nothing beyond the barriers already there).
fn trace_enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("GALA_GPU_TRACE").is_ok_and(|v| v == "1"))
}

impl Context {
    /// Starts recording a command buffer.
    pub fn record(&self) -> Result<Recorder<'_>> {
        let d = &self.shared.device;
        // SAFETY: valid device; handles destroyed in Recorder::drop.
        unsafe {
            let pool = d
                .create_command_pool(
                    &vk::CommandPoolCreateInfo::default()
                        .queue_family_index(self.queue_family)
                        .flags(vk::CommandPoolCreateFlags::TRANSIENT),
                    None,
                )
                .map_err(|e| Error::Gpu(format!("command pool: {e}")))?;
            let cb = match d.allocate_command_buffers(
                &vk::CommandBufferAllocateInfo::default()
                    .command_pool(pool)
                    .level(vk::CommandBufferLevel::PRIMARY)
                    .command_buffer_count(1),
            ) {
                Ok(c) => c[0],
                Err(e) => {
                    d.destroy_command_pool(pool, None);
                    return Err(Error::Gpu(format!("command buffer: {e}")));
                }
            };
            let queries = if self.info().timestamp_period_ns.is_some() {
                d.create_query_pool(
                    &vk::QueryPoolCreateInfo::default()
                        .query_type(vk::QueryType::TIMESTAMP)
                        .query_count(MAX_QUERIES),
                    None,
                )
                .ok()
            } else {
                None
            };
            let mut rec = Recorder {
                ctx: self,
                pool,
                cb,
                queries,
                labels: Vec::new(),
                pending: false,
                trace: trace_enabled(),
            };
            d.begin_command_buffer(
                cb,
                &vk::CommandBufferBeginInfo::default()
                    .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT),
            )
            .map_err(|e| Error::Gpu(format!("begin command buffer: {e}")))?;
            if let Some(q) = rec.queries {
                d.cmd_reset_query_pool(cb, q, 0, MAX_QUERIES);
            }
            if rec.trace {
                rec.timestamp("begin");
            }
            rec.pending = false;
            Ok(rec)
        }
    }
}

impl<'a> Recorder<'a> {
    /// The context this recorder belongs to.
    pub fn ctx(&self) -> &'a Context {
        self.ctx
    }

    fn barrier_if_needed(&mut self) {
        if !self.pending {
            return;
        }
        let mb = [vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(
                vk::AccessFlags::SHADER_READ
                    | vk::AccessFlags::SHADER_WRITE
                    | vk::AccessFlags::TRANSFER_READ
                    | vk::AccessFlags::TRANSFER_WRITE
                    | vk::AccessFlags::INDIRECT_COMMAND_READ,
            )];
        // SAFETY: recording state.
        unsafe {
            self.ctx.shared.device.cmd_pipeline_barrier(
                self.cb,
                vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::COMPUTE_SHADER
                    | vk::PipelineStageFlags::TRANSFER
                    | vk::PipelineStageFlags::DRAW_INDIRECT,
                vk::DependencyFlags::empty(),
                &mb,
                &[],
                &[],
            );
        }
        self.pending = false;
    }

    fn bind(&mut self, k: &Kernel, buffers: &[Binding<'a>], push: &[u8]) -> Result<()> {
        if buffers.len() as u32 != k.bindings || push.len() as u32 != k.push_size {
            return Err(Error::Gpu(format!(
                "{}: dispatched with {} buffers/{} push bytes, built for {}/{}",
                k.name,
                buffers.len(),
                push.len(),
                k.bindings,
                k.push_size
            )));
        }
        self.barrier_if_needed();
        let infos: Vec<[vk::DescriptorBufferInfo; 1]> = buffers
            .iter()
            .map(|b| {
                [vk::DescriptorBufferInfo::default()
                    .buffer(b.buffer)
                    .offset(0)
                    .range(b.bytes)]
            })
            .collect();
        let writes: Vec<vk::WriteDescriptorSet> = infos
            .iter()
            .enumerate()
            .map(|(i, info)| {
                vk::WriteDescriptorSet::default()
                    .dst_binding(i as u32)
                    .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                    .buffer_info(info)
            })
            .collect();
        let d = &self.ctx.shared.device;
        // SAFETY: recording state; layout and pipeline match (checked above).
        unsafe {
            d.cmd_bind_pipeline(self.cb, vk::PipelineBindPoint::COMPUTE, k.pipeline);
            if !writes.is_empty() {
                self.ctx.shared.push_descriptor.cmd_push_descriptor_set(
                    self.cb,
                    vk::PipelineBindPoint::COMPUTE,
                    k.layout,
                    0,
                    &writes,
                );
            }
            if !push.is_empty() {
                d.cmd_push_constants(self.cb, k.layout, vk::ShaderStageFlags::COMPUTE, 0, push);
            }
        }
        Ok(())
    }

    /// Records `kernel` over `groups` workgroups with `buffers` at bindings `0..n` and
    /// push constants `push`. A zero group count records nothing.
    pub fn dispatch<P: Pod>(
        &mut self,
        kernel: &Kernel,
        buffers: &[Binding<'a>],
        push: &P,
        groups: [u32; 3],
    ) -> Result<()> {
        if groups.contains(&0) {
            return Ok(());
        }
        let max = self.ctx.info().max_workgroup_count;
        if groups.iter().zip(max).any(|(g, m)| *g > m) {
            return Err(Error::Gpu(format!(
                "{}: {groups:?} workgroups exceed the device limit {max:?}",
                kernel.name
            )));
        }
        self.bind(kernel, buffers, bytemuck::bytes_of(push))?;
        // SAFETY: recording state, pipeline bound.
        unsafe {
            self.ctx
                .shared
                .device
                .cmd_dispatch(self.cb, groups[0], groups[1], groups[2])
        };
        self.pending = true;
        self.trace_mark(&kernel.name);
        Ok(())
    }

    /// Records `kernel` with its workgroup counts read on the device from
    /// `args[offset..offset + 3]` (written by an earlier dispatch).
    pub fn dispatch_indirect<P: Pod>(
        &mut self,
        kernel: &Kernel,
        buffers: &[Binding<'a>],
        push: &P,
        args: &'a Buffer<u32>,
        offset: usize,
    ) -> Result<()> {
        if offset + 3 > args.len() {
            return Err(Error::Gpu("indirect arguments out of range".into()));
        }
        self.bind(kernel, buffers, bytemuck::bytes_of(push))?;
        // SAFETY: recording state; args in bounds.
        unsafe {
            self.ctx.shared.device.cmd_dispatch_indirect(
                self.cb,
                args.handle(),
                (offset * 4) as u64,
            )
        };
        self.pending = true;
        self.trace_mark(&kernel.name);
        Ok(())
    }

    /// Sets every 32-bit word of `buf` to `word`.
    pub fn fill<T: Pod>(&mut self, buf: &'a Buffer<T>, word: u32) {
        self.barrier_if_needed();
        // SAFETY: recording state; whole-buffer fill.
        unsafe {
            self.ctx
                .shared
                .device
                .cmd_fill_buffer(self.cb, buf.handle(), 0, vk::WHOLE_SIZE, word)
        };
        self.pending = true;
        self.trace_mark("fill");
    }

    /// Copies all of `src` into the start of `dst` (`dst` must be at least as long).
    pub fn copy<T: Pod>(&mut self, src: &'a Buffer<T>, dst: &'a Buffer<T>) -> Result<()> {
        self.copy_range(src, 0, dst, 0, src.len())
    }

    /// Copies `count` elements from `src[src_at..]` to `dst[dst_at..]`.
    pub fn copy_range<T: Pod>(
        &mut self,
        src: &'a Buffer<T>,
        src_at: usize,
        dst: &'a Buffer<T>,
        dst_at: usize,
        count: usize,
    ) -> Result<()> {
        if src_at + count > src.len() || dst_at + count > dst.len() {
            return Err(Error::Gpu("copy out of range".into()));
        }
        let e = std::mem::size_of::<T>() as u64;
        self.copy_raw(
            src.handle(),
            src_at as u64 * e,
            dst.handle(),
            dst_at as u64 * e,
            count as u64 * e,
        );
        Ok(())
    }

    pub(crate) fn copy_raw(
        &mut self,
        src: vk::Buffer,
        src_at: u64,
        dst: vk::Buffer,
        dst_at: u64,
        bytes: u64,
    ) {
        if bytes == 0 {
            return;
        }
        self.barrier_if_needed();
        let region = [vk::BufferCopy::default()
            .src_offset(src_at)
            .dst_offset(dst_at)
            .size(bytes)];
        // SAFETY: recording state; callers check ranges.
        unsafe {
            self.ctx
                .shared
                .device
                .cmd_copy_buffer(self.cb, src, dst, &region)
        };
        self.pending = true;
        self.trace_mark("copy");
    }

    /// A timestamp after a command when tracing: the barrier the next command records
    /// makes the difference to the previous mark that command's time.
    fn trace_mark(&mut self, name: &str) {
        if self.trace {
            self.barrier_if_needed();
            self.timestamp(&format!("#{name}"));
        }
    }

    /// Writes a timestamp after all earlier commands complete (no-op without timestamp
    /// support or beyond 256 marks).
    pub fn timestamp(&mut self, label: &str) {
        let Some(q) = self.queries else { return };
        let i = self.labels.len() as u32;
        if i >= MAX_QUERIES {
            return;
        }
        // SAFETY: recording state; query i was reset at begin.
        unsafe {
            self.ctx.shared.device.cmd_write_timestamp(
                self.cb,
                vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                q,
                i,
            )
        };
        self.labels.push(label.to_string());
    }

    /// Submits, waits for completion, and returns the timestamps.
    pub fn submit_wait(mut self) -> Result<Timings> {
        let d = &self.ctx.shared.device;
        let mb = [vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(vk::AccessFlags::HOST_READ)];
        // SAFETY: recording state; the fence is waited on before anything is freed.
        unsafe {
            d.cmd_pipeline_barrier(
                self.cb,
                vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &mb,
                &[],
                &[],
            );
            d.end_command_buffer(self.cb)
                .map_err(|e| Error::Gpu(format!("end command buffer: {e}")))?;
            let fence = d
                .create_fence(&vk::FenceCreateInfo::default(), None)
                .map_err(|e| Error::Gpu(format!("fence: {e}")))?;
            let cbs = [self.cb];
            let submit = [vk::SubmitInfo::default().command_buffers(&cbs)];
            let r = {
                let q = self.ctx.queue.lock().unwrap_or_else(|e| e.into_inner());
                d.queue_submit(*q, &submit, fence)
            };
            let r = r.and_then(|_| d.wait_for_fences(&[fence], true, u64::MAX));
            d.destroy_fence(fence, None);
            r.map_err(|e| Error::Gpu(format!("submission failed: {e}")))?;
            let mut marks = Vec::new();
            if let (Some(q), false) = (self.queries, self.labels.is_empty()) {
                let mut ticks = vec![0u64; self.labels.len()];
                d.get_query_pool_results(q, 0, &mut ticks, vk::QueryResultFlags::TYPE_64)
                    .map_err(|e| Error::Gpu(format!("timestamps: {e}")))?;
                let period = self.ctx.info().timestamp_period_ns.unwrap_or(1.0);
                let t0 = ticks[0];
                for (l, t) in self.labels.drain(..).zip(ticks) {
                    marks.push((l, t.wrapping_sub(t0) as f64 * period * 1e-6));
                }
            }
            if self.trace {
                let mut line = String::from("gpu trace:");
                for w in marks.windows(2) {
                    if let Some(name) = w[1].0.strip_prefix('#') {
                        line.push_str(&format!(" {name} {:.2}", w[1].1 - w[0].1));
                    }
                }
                eprintln!("{line}");
                marks.retain(|m| m.0 != "begin" && !m.0.starts_with('#'));
            }
            Ok(Timings { marks })
        }
    }
}

impl Drop for Recorder<'_> {
    fn drop(&mut self) {
        let d = &self.ctx.shared.device;
        // SAFETY: submit_wait waited; an unsubmitted buffer was never queued.
        unsafe {
            if let Some(q) = self.queries.take() {
                d.destroy_query_pool(q, None);
            }
            d.destroy_command_pool(self.pool, None);
        }
    }
}
