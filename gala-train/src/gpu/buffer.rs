//! Device memory and typed storage buffers.
//!
//! Allocation: one `VkDeviceMemory` per buffer (docs/gpu.md says why: the rasterizer holds
//! tens of long-lived, grow-only buffers, far below `maxMemoryAllocationCount`, so a
//! sub-allocator such as gpu-allocator would add a dependency tree and buy nothing).

use std::marker::PhantomData;
use std::sync::Arc;

use ash::vk;
use bytemuck::Pod;

use super::context::{Context, Shared};
use crate::{Error, Result};

/// A storage buffer of `len` elements of `T` on the device.
///
/// On unified-memory devices (lavapipe, integrated GPUs) the memory is mapped and
/// [`Buffer::write`]/[`Buffer::read`] are plain copies; elsewhere they go through a
/// host-visible staging buffer and a copy command.
pub struct Buffer<T: Pod> {
    shared: Arc<Shared>,
    buffer: vk::Buffer,
    memory: vk::DeviceMemory,
    bytes: u64,
    len: usize,
    mapped: Option<*mut u8>,
    _t: PhantomData<T>,
}

// SAFETY: the mapping is only touched through &self/&mut self methods that copy bytes;
// Vulkan handles are plain ids.
unsafe impl<T: Pod> Send for Buffer<T> {}
unsafe impl<T: Pod> Sync for Buffer<T> {}

/// A buffer bound to a dispatch; the lifetime keeps the buffer alive while recorded.
#[derive(Clone, Copy)]
pub struct Binding<'a> {
    pub(crate) buffer: vk::Buffer,
    pub(crate) bytes: u64,
    _life: PhantomData<&'a ()>,
}

/// Where a buffer lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Location {
    /// Device-local; mapped too when the device has unified memory.
    Device,
    /// Host-visible staging memory (cached when possible, for reads).
    Staging,
}

fn find_memory(
    props: &vk::PhysicalDeviceMemoryProperties,
    bits: u32,
    wanted: &[vk::MemoryPropertyFlags],
) -> Option<u32> {
    for w in wanted {
        for i in 0..props.memory_type_count {
            if bits & (1 << i) != 0 && props.memory_types[i as usize].property_flags.contains(*w) {
                return Some(i);
            }
        }
    }
    None
}

impl<T: Pod> Buffer<T> {
    pub(crate) fn create(ctx: &Context, len: usize, loc: Location) -> Result<Buffer<T>> {
        let elem = std::mem::size_of::<T>() as u64;
        let raw = (len as u64)
            .checked_mul(elem)
            .ok_or_else(|| Error::Gpu("buffer size overflows".into()))?;
        // Storage arrays are addressed in 4-byte words; Vulkan forbids empty buffers.
        let bytes = raw.div_ceil(16).max(1) * 16;
        let limit = ctx.info().max_storage_buffer_range;
        if loc == Location::Device && bytes > limit {
            return Err(Error::Gpu(format!(
                "a buffer of {bytes} bytes exceeds this device's maxStorageBufferRange \
                 ({limit} bytes); use fewer Gaussians or a smaller image"
            )));
        }
        if loc == Location::Device {
            // Every device allocation stays inside the budget, checked before it is made
            // (the backstop behind the commands' up-front estimates).
            super::budget::check(ctx, bytes, "this buffer")?;
        }
        let sh = &ctx.shared;
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST
            | vk::BufferUsageFlags::INDIRECT_BUFFER;
        let bci = vk::BufferCreateInfo::default()
            .size(bytes)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        use vk::MemoryPropertyFlags as M;
        // SAFETY: valid device and create info; every handle is destroyed on error or drop.
        unsafe {
            let buffer = sh
                .device
                .create_buffer(&bci, None)
                .map_err(|e| Error::Gpu(format!("vkCreateBuffer({bytes} bytes): {e}")))?;
            let req = sh.device.get_buffer_memory_requirements(buffer);
            let wanted: &[M] = match (loc, ctx.info().unified_memory) {
                (Location::Device, true) => &[
                    M::DEVICE_LOCAL | M::HOST_VISIBLE | M::HOST_COHERENT,
                    M::DEVICE_LOCAL,
                ],
                (Location::Device, false) => &[M::DEVICE_LOCAL, M::empty()],
                (Location::Staging, _) => &[
                    M::HOST_VISIBLE | M::HOST_COHERENT | M::HOST_CACHED,
                    M::HOST_VISIBLE | M::HOST_COHERENT,
                ],
            };
            let Some(type_index) = find_memory(&sh.memory_props, req.memory_type_bits, wanted)
            else {
                sh.device.destroy_buffer(buffer, None);
                return Err(Error::Gpu("no suitable memory type".into()));
            };
            let flags = sh.memory_props.memory_types[type_index as usize].property_flags;
            let ai = vk::MemoryAllocateInfo::default()
                .allocation_size(req.size)
                .memory_type_index(type_index);
            let memory = match sh.device.allocate_memory(&ai, None) {
                Ok(m) => m,
                Err(e) => {
                    sh.device.destroy_buffer(buffer, None);
                    return Err(Error::Gpu(format!(
                        "out of device memory allocating {} MiB: {e}",
                        req.size >> 20
                    )));
                }
            };
            if let Err(e) = sh.device.bind_buffer_memory(buffer, memory, 0) {
                sh.device.destroy_buffer(buffer, None);
                sh.device.free_memory(memory, None);
                return Err(Error::Gpu(format!("vkBindBufferMemory: {e}")));
            }
            let mapped = if flags.contains(M::HOST_VISIBLE | M::HOST_COHERENT) {
                match sh
                    .device
                    .map_memory(memory, 0, vk::WHOLE_SIZE, vk::MemoryMapFlags::empty())
                {
                    Ok(p) => Some(p as *mut u8),
                    Err(_) => None,
                }
            } else {
                None
            };
            sh.track_alloc(req.size);
            Ok(Buffer {
                shared: sh.clone(),
                buffer,
                memory,
                bytes: req.size,
                len,
                mapped,
                _t: PhantomData,
            })
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the buffer holds no elements.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes of device memory behind the buffer (≥ `len · size_of::<T>()`, rounded up).
    pub fn device_bytes(&self) -> u64 {
        self.bytes
    }

    /// The buffer as a dispatch argument.
    pub fn bind(&self) -> Binding<'_> {
        Binding {
            buffer: self.buffer,
            bytes: vk::WHOLE_SIZE,
            _life: PhantomData,
        }
    }

    /// The raw handle.
    pub fn handle(&self) -> vk::Buffer {
        self.buffer
    }

    /// Copies `data` into elements `0..data.len()` (waits for completion when staged).
    /// Must not race a running submission that uses this buffer.
    pub fn write(&self, ctx: &Context, data: &[T]) -> Result<()> {
        self.write_at(ctx, 0, data)
    }

    /// Copies `data` into elements `offset..offset + data.len()`.
    pub fn write_at(&self, ctx: &Context, offset: usize, data: &[T]) -> Result<()> {
        if offset + data.len() > self.len {
            return Err(Error::Gpu(format!(
                "write of {} elements at {offset} into a buffer of {}",
                data.len(),
                self.len
            )));
        }
        if data.is_empty() {
            return Ok(());
        }
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let at = (offset * std::mem::size_of::<T>()) as u64;
        if let Some(p) = self.mapped {
            // SAFETY: in-bounds (checked above) copy into coherent mapped memory.
            unsafe {
                std::ptr::copy_nonoverlapping(bytes.as_ptr(), p.add(at as usize), bytes.len())
            };
            return Ok(());
        }
        let staging = Buffer::<u8>::create(ctx, bytes.len(), Location::Staging)?;
        let p = staging
            .mapped
            .ok_or_else(|| Error::Gpu("staging memory not mappable".into()))?;
        // SAFETY: staging holds at least bytes.len() bytes.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), p, bytes.len()) };
        let mut rec = ctx.record()?;
        rec.copy_raw(staging.buffer, 0, self.buffer, at, bytes.len() as u64);
        rec.submit_wait()?;
        Ok(())
    }

    /// Reads the whole buffer back.
    pub fn read(&self, ctx: &Context) -> Result<Vec<T>> {
        self.read_range(ctx, 0, self.len)
    }

    /// Reads elements `offset..offset + count` back.
    pub fn read_range(&self, ctx: &Context, offset: usize, count: usize) -> Result<Vec<T>> {
        if offset + count > self.len {
            return Err(Error::Gpu(format!(
                "read of {count} elements at {offset} from a buffer of {}",
                self.len
            )));
        }
        let mut out = vec![T::zeroed(); count];
        if count == 0 {
            return Ok(out);
        }
        let dst: &mut [u8] = bytemuck::cast_slice_mut(&mut out);
        let at = (offset * std::mem::size_of::<T>()) as u64;
        if let Some(p) = self.mapped {
            // SAFETY: in-bounds copy out of coherent mapped memory; the caller has waited.
            unsafe {
                std::ptr::copy_nonoverlapping(p.add(at as usize), dst.as_mut_ptr(), dst.len())
            };
            return Ok(out);
        }
        let staging = Buffer::<u8>::create(ctx, dst.len(), Location::Staging)?;
        let mut rec = ctx.record()?;
        rec.copy_raw(self.buffer, at, staging.buffer, 0, dst.len() as u64);
        rec.submit_wait()?;
        let p = staging
            .mapped
            .ok_or_else(|| Error::Gpu("staging memory not mappable".into()))?;
        // SAFETY: staging holds dst.len() bytes and the copy has completed.
        unsafe { std::ptr::copy_nonoverlapping(p, dst.as_mut_ptr(), dst.len()) };
        Ok(out)
    }

    /// Sets every byte to zero now (a one-command submission).
    pub fn zero(&self, ctx: &Context) -> Result<()> {
        self.fill_u32(ctx, 0)
    }

    /// Sets every 32-bit word to `word` now (`f32` 1.0 is `0x3f80_0000`).
    pub fn fill_u32(&self, ctx: &Context, word: u32) -> Result<()> {
        if let Some(p) = self.mapped {
            // SAFETY: the mapping covers `bytes`, a multiple of 16.
            let words =
                unsafe { std::slice::from_raw_parts_mut(p as *mut u32, (self.bytes / 4) as usize) };
            words.fill(word);
            return Ok(());
        }
        let mut rec = ctx.record()?;
        rec.fill(self, word);
        rec.submit_wait()?;
        Ok(())
    }
}

impl<T: Pod> Drop for Buffer<T> {
    fn drop(&mut self) {
        // SAFETY: the caller never drops a buffer a pending submission uses (submissions
        // wait before returning), so the handles are idle.
        unsafe {
            if self.mapped.is_some() {
                self.shared.device.unmap_memory(self.memory);
            }
            self.shared.device.destroy_buffer(self.buffer, None);
            self.shared.device.free_memory(self.memory, None);
        }
        self.shared.track_free(self.bytes);
    }
}

impl Context {
    /// A zero-filled buffer of `len` elements.
    pub fn buffer<T: Pod>(&self, len: usize) -> Result<Buffer<T>> {
        let b = Buffer::create(self, len, Location::Device)?;
        b.zero(self)?;
        Ok(b)
    }

    /// A buffer without initialisation (contents undefined until written).
    pub fn buffer_uninit<T: Pod>(&self, len: usize) -> Result<Buffer<T>> {
        Buffer::create(self, len, Location::Device)
    }

    /// A buffer holding a copy of `data`.
    pub fn upload<T: Pod>(&self, data: &[T]) -> Result<Buffer<T>> {
        let b = Buffer::create(self, data.len(), Location::Device)?;
        b.write(self, data)?;
        Ok(b)
    }
}
