//! Compute pipelines from embedded SPIR-V: storage buffers at `@group(0) @binding(0..n)`
//! (push descriptors, so a dispatch needs no descriptor pool) and one push-constant block.

use std::ffi::CString;
use std::sync::Arc;

use ash::vk;

use super::context::{Context, Shared};
use crate::{Error, Result};

/// One compute entry point with its layout; cheap to clone through `Arc`.
pub struct Kernel {
    shared: Arc<Shared>,
    pub(crate) pipeline: vk::Pipeline,
    pub(crate) layout: vk::PipelineLayout,
    set_layout: vk::DescriptorSetLayout,
    module: vk::ShaderModule,
    pub(crate) bindings: u32,
    pub(crate) push_size: u32,
    pub(crate) name: String,
}

impl Drop for Kernel {
    fn drop(&mut self) {
        // SAFETY: kernels are dropped after the device is idle or when no submission uses
        // them (submissions wait before returning).
        unsafe {
            let d = &self.shared.device;
            d.destroy_pipeline(self.pipeline, None);
            d.destroy_pipeline_layout(self.layout, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
            d.destroy_shader_module(self.module, None);
        }
    }
}

impl Kernel {
    /// Entry-point name, for error messages and timestamps.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Number of storage buffers the kernel binds.
    pub fn bindings(&self) -> u32 {
        self.bindings
    }
}

impl Context {
    /// The compute pipeline for `entry` in `spirv` (one of [`super::shaders`]) with
    /// `bindings` storage buffers and push constants of type `P` (use `()` for none).
    /// Pipelines are created once per context and cached (and in the on-disk pipeline
    /// cache across runs).
    pub fn kernel<P: bytemuck::Pod>(
        &self,
        spirv: &'static [u32],
        entry: &str,
        bindings: u32,
    ) -> Result<Arc<Kernel>> {
        let push_size = std::mem::size_of::<P>() as u32;
        let key = (spirv.as_ptr() as usize, spirv.len(), entry.to_string());
        let mut map = self.kernels.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(k) = map.get(&key) {
            if k.bindings != bindings || k.push_size != push_size {
                return Err(Error::Gpu(format!(
                    "kernel {entry} requested with {bindings} buffers/{push_size} push bytes, \
                     earlier with {}/{}",
                    k.bindings, k.push_size
                )));
            }
            return Ok(k.clone());
        }
        let k = Arc::new(self.create_kernel(spirv, entry, bindings, push_size)?);
        map.insert(key, k.clone());
        Ok(k)
    }

    fn create_kernel(
        &self,
        spirv: &[u32],
        entry: &str,
        bindings: u32,
        push_size: u32,
    ) -> Result<Kernel> {
        if push_size & 3 != 0 || push_size > 128 {
            return Err(Error::Gpu(format!(
                "{entry}: push constants must be a multiple of 4 bytes and at most 128 (got {push_size})"
            )));
        }
        let d = &self.shared.device;
        let err =
            |what: &'static str| move |e: vk::Result| Error::Gpu(format!("{entry}: {what}: {e}"));
        let name = CString::new(entry).map_err(|_| Error::Gpu("bad entry name".into()))?;
        // SAFETY: valid device; SPIR-V comes from our build script (aligned u32 words) and
        // passes spirv-val in tests; each handle is destroyed on the error paths.
        unsafe {
            let module = d
                .create_shader_module(&vk::ShaderModuleCreateInfo::default().code(spirv), None)
                .map_err(err("shader module"))?;
            let binds: Vec<_> = (0..bindings)
                .map(|i| {
                    vk::DescriptorSetLayoutBinding::default()
                        .binding(i)
                        .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                        .descriptor_count(1)
                        .stage_flags(vk::ShaderStageFlags::COMPUTE)
                })
                .collect();
            let set_layout = match d.create_descriptor_set_layout(
                &vk::DescriptorSetLayoutCreateInfo::default()
                    .flags(vk::DescriptorSetLayoutCreateFlags::PUSH_DESCRIPTOR_KHR)
                    .bindings(&binds),
                None,
            ) {
                Ok(l) => l,
                Err(e) => {
                    d.destroy_shader_module(module, None);
                    return Err(err("set layout")(e));
                }
            };
            let ranges = [vk::PushConstantRange::default()
                .stage_flags(vk::ShaderStageFlags::COMPUTE)
                .offset(0)
                .size(push_size)];
            let sets = [set_layout];
            let mut lci = vk::PipelineLayoutCreateInfo::default().set_layouts(&sets);
            if push_size > 0 {
                lci = lci.push_constant_ranges(&ranges);
            }
            let layout = match d.create_pipeline_layout(&lci, None) {
                Ok(l) => l,
                Err(e) => {
                    d.destroy_descriptor_set_layout(set_layout, None);
                    d.destroy_shader_module(module, None);
                    return Err(err("pipeline layout")(e));
                }
            };
            let stage = vk::PipelineShaderStageCreateInfo::default()
                .stage(vk::ShaderStageFlags::COMPUTE)
                .module(module)
                .name(&name);
            let ci = [vk::ComputePipelineCreateInfo::default()
                .stage(stage)
                .layout(layout)];
            let pipeline = match d.create_compute_pipelines(self.pipeline_cache, &ci, None) {
                Ok(p) => p[0],
                Err((_, e)) => {
                    d.destroy_pipeline_layout(layout, None);
                    d.destroy_descriptor_set_layout(set_layout, None);
                    d.destroy_shader_module(module, None);
                    return Err(err("compute pipeline")(e));
                }
            };
            Ok(Kernel {
                shared: self.shared.clone(),
                pipeline,
                layout,
                set_layout,
                module,
                bindings,
                push_size,
                name: super::shaders::ALL
                    .iter()
                    // By content: a `const` slice need not keep one address across uses.
                    .find(|(_, w)| *w == spirv)
                    .map(|(stem, _)| format!("{stem}::{entry}"))
                    .unwrap_or_else(|| entry.to_string()),
            })
        }
    }
}
