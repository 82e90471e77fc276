//! Instance, device choice, feature checks, validation messages, the pipeline cache.

use std::collections::HashMap;
use std::ffi::{c_void, CStr, CString};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once};

use ash::vk;

use super::kernel::Kernel;
use crate::{Error, Result};

/// What to install when Vulkan is missing: one line, shown by the CLI.
pub(crate) const INSTALL_HINT: &str =
    "install libvulkan1 and mesa-vulkan-drivers (lavapipe, CPU) or your GPU's Vulkan driver";

/// Options of [`Context::with_options`].
#[derive(Clone, Debug, Default)]
pub struct ContextOptions {
    /// Enable VK_LAYER_KHRONOS_validation (+ synchronization validation) and record every
    /// warning/error it reports (see [`Context::take_validation_messages`]).
    pub validation: bool,
    /// Substring (case-insensitive) of the device name to use; `None` reads `GALA_VK_DEVICE`.
    pub device: Option<String>,
    /// Do not print the chosen device (tests print it once anyway).
    pub quiet: bool,
    /// Pretend the device lacks float atomics (tests of the compare-and-swap kernels).
    pub no_float_atomics: bool,
    /// Device-memory budget in MiB (at most the device-local heap); `None` reads
    /// `GALA_GPU_BUDGET_MIB` (see [`super::budget`]), else the whole heap.
    pub memory_budget_mib: Option<u64>,
}

/// Kind of physical device, in order of preference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceKind {
    /// A discrete GPU.
    Discrete,
    /// An integrated GPU.
    Integrated,
    /// A virtual GPU.
    Virtual,
    /// A CPU implementation (lavapipe/llvmpipe, SwiftShader).
    Cpu,
    /// Anything else.
    Other,
}

/// What the chosen device is and supports; kernels pick their variants from this.
#[derive(Clone, Debug)]
pub struct DeviceInfo {
    /// Device name as the driver reports it (`llvmpipe (LLVM 15.0.6, 256 bits)`).
    pub name: String,
    /// Driver name (`llvmpipe`, `NVIDIA`).
    pub driver_name: String,
    /// Driver version string (`Mesa 25.0.7`).
    pub driver_info: String,
    /// Device kind.
    pub kind: DeviceKind,
    /// PCI vendor id (0x10de NVIDIA, 0x1002 AMD, 0x8086 Intel, 0x10005 Mesa).
    pub vendor_id: u32,
    /// Vulkan API version of the device, `(major, minor, patch)`.
    pub api_version: (u32, u32, u32),
    /// Default subgroup size (lavapipe 8, NVIDIA 32, AMD 64): kernels must read
    /// `@builtin(subgroup_size)` rather than assume a value; this is for choosing variants.
    pub subgroup_size: u32,
    /// Smallest and largest subgroup sizes the device may use.
    pub subgroup_size_range: (u32, u32),
    /// `shaderBufferFloat32AtomicAdd`: kernels with `atomicAdd` on `atomic<f32>` may be
    /// used; without it, wrappers must pick their compare-and-swap variant.
    pub float_atomic_add: bool,
    /// Nanoseconds per timestamp tick; `None` when the queue has no timestamps.
    pub timestamp_period_ns: Option<f64>,
    /// Largest storage-buffer binding, bytes (lavapipe: 128 MiB).
    pub max_storage_buffer_range: u64,
    /// Largest workgroup count per dimension.
    pub max_workgroup_count: [u32; 3],
    /// Shared memory per workgroup, bytes.
    pub max_shared_memory: u32,
    /// Bytes of device-local memory (the largest device-local heap).
    pub device_local_bytes: u64,
    /// True when device-local memory is also host-visible (lavapipe, integrated, ReBAR
    /// used on purpose): buffers are then mapped directly, no staging copies.
    pub unified_memory: bool,
    /// Bytes of device memory this process may hold at once ([`super::budget`]): the
    /// device-local heap, or less when `GALA_GPU_BUDGET_MIB` / the options ask for less.
    pub memory_budget: u64,
}

impl DeviceInfo {
    /// True on CPU implementations (lavapipe): shared memory is slow there, subgroup
    /// broadcasts are fast (DESIGN §7).
    pub fn is_cpu(&self) -> bool {
        self.kind == DeviceKind::Cpu
    }
}

/// Device state shared by the context, buffers and kernels (destroyed last).
pub(crate) struct Shared {
    pub(crate) entry: ash::Entry,
    pub(crate) instance: ash::Instance,
    pub(crate) device: ash::Device,
    pub(crate) push_descriptor: ash::khr::push_descriptor::Device,
    pub(crate) memory_props: vk::PhysicalDeviceMemoryProperties,
    pub(crate) bytes_now: AtomicU64,
    pub(crate) bytes_peak: AtomicU64,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    messages: *mut Mutex<Vec<String>>,
}

// SAFETY: the raw pointer is a leaked Box owned by Shared, accessed only behind its Mutex.
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl Shared {
    pub(crate) fn track_alloc(&self, bytes: u64) {
        let now = self.bytes_now.fetch_add(bytes, Ordering::Relaxed) + bytes;
        self.bytes_peak.fetch_max(now, Ordering::Relaxed);
    }
    pub(crate) fn track_free(&self, bytes: u64) {
        self.bytes_now.fetch_sub(bytes, Ordering::Relaxed);
    }
}

impl Drop for Shared {
    fn drop(&mut self) {
        // SAFETY: every buffer/kernel holds an Arc<Shared>, so nothing uses the device now.
        unsafe {
            let _ = self.device.device_wait_idle();
            self.device.destroy_device(None);
            if let Some((du, m)) = self.debug.take() {
                du.destroy_debug_utils_messenger(m, None);
            }
            self.instance.destroy_instance(None);
            drop(Box::from_raw(self.messages));
        }
        let _ = &self.entry;
    }
}

/// A Vulkan device with one compute queue: the entry point of the GPU runtime.
pub struct Context {
    pub(crate) shared: Arc<Shared>,
    pub(crate) queue: Mutex<vk::Queue>,
    pub(crate) queue_family: u32,
    pub(crate) pipeline_cache: vk::PipelineCache,
    pub(crate) kernels: Mutex<HashMap<(usize, usize, String), Arc<Kernel>>>,
    info: DeviceInfo,
    cache_path: Option<std::path::PathBuf>,
}

unsafe extern "system" fn on_message(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    if severity.intersects(
        vk::DebugUtilsMessageSeverityFlagsEXT::WARNING
            | vk::DebugUtilsMessageSeverityFlagsEXT::ERROR,
    ) && !data.is_null()
        && !user.is_null()
    {
        let d = &*data;
        let msg = if d.p_message.is_null() {
            String::from("(no message)")
        } else {
            CStr::from_ptr(d.p_message).to_string_lossy().into_owned()
        };
        eprintln!("vulkan validation [{severity:?}]: {msg}");
        let store = &*(user as *const Mutex<Vec<String>>);
        if let Ok(mut v) = store.lock() {
            v.push(msg);
        }
    }
    vk::FALSE
}

fn vk_err(what: &str) -> impl Fn(vk::Result) -> Error + '_ {
    move |e| Error::Gpu(format!("{what}: {e}"))
}

fn cstr(bytes: &[std::ffi::c_char]) -> String {
    // SAFETY: Vulkan property strings are NUL-terminated fixed arrays.
    unsafe { CStr::from_ptr(bytes.as_ptr()) }
        .to_string_lossy()
        .into_owned()
}

impl Context {
    /// A context on the preferred device (discrete > integrated > CPU; `GALA_VK_DEVICE`
    /// chooses by name). Validation is on when `GALA_VK_VALIDATION=1`.
    pub fn new() -> Result<Context> {
        use std::io::IsTerminal;
        let validation = std::env::var("GALA_VK_VALIDATION").is_ok_and(|v| v == "1");
        // The device line is a status line: only on a terminal (or GALA_VERBOSE=1), so a
        // failing command's error stays its only line.
        let verbose = std::env::var("GALA_VERBOSE").is_ok_and(|v| v == "1");
        Context::with_options(&ContextOptions {
            validation,
            quiet: !(verbose || std::io::stderr().is_terminal()),
            ..Default::default()
        })
    }

    /// A context with the validation layer on and every warning/error recorded: tests
    /// assert [`Context::take_validation_messages`] is empty at the end.
    pub fn new_for_tests() -> Result<Context> {
        Context::with_options(&ContextOptions {
            validation: true,
            ..Default::default()
        })
    }

    /// A context with explicit options.
    pub fn with_options(opts: &ContextOptions) -> Result<Context> {
        // SAFETY: loading the system loader library; failure is an error, not UB.
        let entry = unsafe { ash::Entry::load() }
            .map_err(|e| Error::NoVulkan(format!("no Vulkan loader ({e}); {INSTALL_HINT}")))?;
        // SAFETY: plain queries on a loaded entry.
        let loader_version = unsafe { entry.try_enumerate_instance_version() }
            .ok()
            .flatten()
            .unwrap_or(vk::API_VERSION_1_0);
        if loader_version < vk::API_VERSION_1_3 {
            return Err(Error::NoVulkan(format!(
                "the Vulkan loader is {}.{}, 1.3 is needed; {INSTALL_HINT}",
                vk::api_version_major(loader_version),
                vk::api_version_minor(loader_version)
            )));
        }
        let app_name = CString::new("gala-train").unwrap();
        let app = vk::ApplicationInfo::default()
            .application_name(&app_name)
            .engine_name(&app_name)
            .api_version(vk::API_VERSION_1_3);
        let layer_name = CString::new("VK_LAYER_KHRONOS_validation").unwrap();
        let mut layers = Vec::new();
        let mut exts = Vec::new();
        if opts.validation {
            // SAFETY: plain query.
            let available = unsafe { entry.enumerate_instance_layer_properties() }
                .map_err(vk_err("enumerating layers"))?;
            if !available
                .iter()
                .any(|l| cstr(&l.layer_name) == "VK_LAYER_KHRONOS_validation")
            {
                return Err(Error::Gpu(
                    "VK_LAYER_KHRONOS_validation is not installed (install vulkan-validationlayers)"
                        .into(),
                ));
            }
            layers.push(layer_name.as_ptr());
            exts.push(ash::ext::debug_utils::NAME.as_ptr());
        }
        let messages: *mut Mutex<Vec<String>> = Box::into_raw(Box::new(Mutex::new(Vec::new())));
        let enabled_sync = [vk::ValidationFeatureEnableEXT::SYNCHRONIZATION_VALIDATION];
        let mut validation_features =
            vk::ValidationFeaturesEXT::default().enabled_validation_features(&enabled_sync);
        let mut messenger_info = vk::DebugUtilsMessengerCreateInfoEXT::default()
            .message_severity(
                vk::DebugUtilsMessageSeverityFlagsEXT::WARNING
                    | vk::DebugUtilsMessageSeverityFlagsEXT::ERROR,
            )
            .message_type(
                vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                    | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                    | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
            )
            .pfn_user_callback(Some(on_message))
            .user_data(messages as *mut c_void);
        let mut ci = vk::InstanceCreateInfo::default()
            .application_info(&app)
            .enabled_layer_names(&layers)
            .enabled_extension_names(&exts);
        if opts.validation {
            ci = ci
                .push_next(&mut validation_features)
                .push_next(&mut messenger_info);
        }
        // SAFETY: valid create info; all pointers live through the call.
        let instance = match unsafe { entry.create_instance(&ci, None) } {
            Ok(i) => i,
            Err(e) => {
                // SAFETY: not shared yet.
                drop(unsafe { Box::from_raw(messages) });
                return Err(match e {
                    vk::Result::ERROR_INCOMPATIBLE_DRIVER => {
                        Error::NoVulkan(format!("no Vulkan driver found; {INSTALL_HINT}"))
                    }
                    vk::Result::ERROR_LAYER_NOT_PRESENT => Error::Gpu(
                        "VK_LAYER_KHRONOS_validation missing (install vulkan-validationlayers)"
                            .into(),
                    ),
                    e => Error::NoVulkan(format!("vkCreateInstance failed ({e}); {INSTALL_HINT}")),
                });
            }
        };
        let debug = if opts.validation {
            let du = ash::ext::debug_utils::Instance::new(&entry, &instance);
            // SAFETY: valid instance with the extension enabled.
            // A fresh create info: the one above is chained into the instance's pNext.
            let mi = vk::DebugUtilsMessengerCreateInfoEXT::default()
                .message_severity(messenger_info.message_severity)
                .message_type(messenger_info.message_type)
                .pfn_user_callback(Some(on_message))
                .user_data(messages as *mut c_void);
            match unsafe { du.create_debug_utils_messenger(&mi, None) } {
                Ok(m) => Some((du, m)),
                Err(e) => {
                    // SAFETY: nothing created on it yet.
                    unsafe { instance.destroy_instance(None) };
                    drop(unsafe { Box::from_raw(messages) });
                    return Err(Error::Gpu(format!("debug messenger: {e}")));
                }
            }
        } else {
            None
        };
        // From here on, `Partial` cleans up on error.
        struct Partial {
            instance: Option<ash::Instance>,
            debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
            messages: *mut Mutex<Vec<String>>,
        }
        impl Drop for Partial {
            fn drop(&mut self) {
                if let Some(inst) = self.instance.take() {
                    // SAFETY: no device was created (or it was handed to Shared).
                    unsafe {
                        if let Some((du, m)) = self.debug.take() {
                            du.destroy_debug_utils_messenger(m, None);
                        }
                        inst.destroy_instance(None);
                        drop(Box::from_raw(self.messages));
                    }
                }
            }
        }
        let mut partial = Partial {
            instance: Some(instance.clone()),
            debug,
            messages,
        };

        let (physical, queue_family, mut info, features) =
            choose_device(&instance, opts.device.clone())?;
        if opts.no_float_atomics {
            info.float_atomic_add = false;
        }
        info.memory_budget =
            super::budget::resolve(opts.memory_budget_mib, info.device_local_bytes)?;

        // Device extensions and features.
        // SAFETY: plain query.
        let dev_exts = unsafe { instance.enumerate_device_extension_properties(physical) }
            .map_err(vk_err("device extensions"))?;
        let has_ext = |n: &CStr| {
            dev_exts
                .iter()
                .any(|e| cstr(&e.extension_name) == n.to_string_lossy())
        };
        if !has_ext(ash::khr::push_descriptor::NAME) {
            return Err(Error::Gpu(format!(
                "{}: VK_KHR_push_descriptor is not supported",
                info.name
            )));
        }
        let mut ext_names = vec![ash::khr::push_descriptor::NAME.as_ptr()];
        let atomic_ext = has_ext(ash::ext::shader_atomic_float::NAME);
        if atomic_ext && info.float_atomic_add {
            ext_names.push(ash::ext::shader_atomic_float::NAME.as_ptr());
        }
        let mut f11 = vk::PhysicalDeviceVulkan11Features::default()
            .storage_buffer16_bit_access(true)
            .uniform_and_storage_buffer16_bit_access(true);
        // vulkanMemoryModel stays off: naga emits GLSL450-model SPIR-V, and enabling it
        // without vulkanMemoryModelDeviceScope makes device-scope atomics invalid.
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default().shader_float16(true);
        let mut f13 = vk::PhysicalDeviceVulkan13Features::default()
            .subgroup_size_control(features.subgroup_size_control)
            .compute_full_subgroups(features.compute_full_subgroups);
        let mut fatomic = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default()
            .shader_buffer_float32_atomics(info.float_atomic_add)
            .shader_buffer_float32_atomic_add(info.float_atomic_add);
        let prio = [1.0f32];
        let queues = [vk::DeviceQueueCreateInfo::default()
            .queue_family_index(queue_family)
            .queue_priorities(&prio)];
        let mut dci = vk::DeviceCreateInfo::default()
            .queue_create_infos(&queues)
            .enabled_extension_names(&ext_names)
            .push_next(&mut f11)
            .push_next(&mut f12)
            .push_next(&mut f13);
        if info.float_atomic_add {
            dci = dci.push_next(&mut fatomic);
        }
        // SAFETY: features were checked as supported in choose_device.
        let device = unsafe { instance.create_device(physical, &dci, None) }
            .map_err(vk_err("vkCreateDevice"))?;
        // SAFETY: queue 0 of the family we created.
        let queue = unsafe { device.get_device_queue(queue_family, 0) };
        let push_descriptor = ash::khr::push_descriptor::Device::new(&instance, &device);
        // SAFETY: plain query.
        let memory_props = unsafe { instance.get_physical_device_memory_properties(physical) };
        partial.instance = None;
        let shared = Arc::new(Shared {
            entry,
            instance,
            device,
            push_descriptor,
            memory_props,
            bytes_now: AtomicU64::new(0),
            bytes_peak: AtomicU64::new(0),
            debug: partial.debug.take(),
            messages,
        });

        // Pipeline cache, keyed by device and driver so a stale blob is never offered.
        let cache_path = cache_dir().map(|d| {
            // SAFETY: plain query.
            let p = unsafe { shared.instance.get_physical_device_properties(physical) };
            d.join(format!(
                "pipelines-{:x}-{:x}-{:x}.bin",
                p.vendor_id, p.device_id, p.driver_version
            ))
        });
        let initial = cache_path
            .as_ref()
            .and_then(|p| std::fs::read(p).ok())
            .unwrap_or_default();
        let pci = vk::PipelineCacheCreateInfo::default().initial_data(&initial);
        // SAFETY: the driver checks the blob's header and ignores a mismatching one.
        let pipeline_cache = match unsafe { shared.device.create_pipeline_cache(&pci, None) } {
            Ok(c) => c,
            Err(_) => unsafe {
                shared
                    .device
                    .create_pipeline_cache(&vk::PipelineCacheCreateInfo::default(), None)
            }
            .map_err(vk_err("pipeline cache"))?,
        };

        static PRINTED: Once = Once::new();
        if !opts.quiet {
            PRINTED.call_once(|| {
                eprintln!(
                    "gpu: {} ({:?}), driver {} {}, Vulkan {}.{}.{}, subgroup size {}{}",
                    info.name,
                    info.kind,
                    info.driver_name,
                    info.driver_info,
                    info.api_version.0,
                    info.api_version.1,
                    info.api_version.2,
                    info.subgroup_size,
                    if info.float_atomic_add {
                        ", float atomics"
                    } else {
                        ", no float atomics (CAS fallback)"
                    }
                );
            });
        }
        Ok(Context {
            shared,
            queue: Mutex::new(queue),
            queue_family,
            pipeline_cache,
            kernels: Mutex::new(HashMap::new()),
            info,
            cache_path,
        })
    }

    /// The chosen device and its capabilities.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// Drains the validation warnings/errors recorded so far (empty without validation).
    pub fn take_validation_messages(&self) -> Vec<String> {
        // SAFETY: the pointer lives as long as Shared.
        let store = unsafe { &*self.shared.messages };
        std::mem::take(&mut *store.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// Device memory held by live buffers now and at most so far, bytes.
    pub fn memory_used(&self) -> (u64, u64) {
        (
            self.shared.bytes_now.load(Ordering::Relaxed),
            self.shared.bytes_peak.load(Ordering::Relaxed),
        )
    }

    /// Resets the peak of [`Context::memory_used`] to the current use.
    pub fn reset_memory_peak(&self) {
        let now = self.shared.bytes_now.load(Ordering::Relaxed);
        self.shared.bytes_peak.store(now, Ordering::Relaxed);
    }

    /// The ash device, for code that needs a raw call this runtime lacks.
    pub fn device(&self) -> &ash::Device {
        &self.shared.device
    }

    /// Writes the pipeline cache to disk (also done on drop).
    pub fn save_pipeline_cache(&self) {
        let Some(path) = &self.cache_path else { return };
        // SAFETY: valid cache handle.
        if let Ok(data) = unsafe {
            self.shared
                .device
                .get_pipeline_cache_data(self.pipeline_cache)
        } {
            let _ = crate::error::write_atomic(path, &data);
        }
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        self.save_pipeline_cache();
        // SAFETY: kernels are dropped with the map (they hold Arc<Shared>, not the cache).
        unsafe {
            let _ = self.shared.device.device_wait_idle();
            self.kernels.lock().map(|mut k| k.clear()).ok();
            self.shared
                .device
                .destroy_pipeline_cache(self.pipeline_cache, None);
        }
    }
}

fn cache_dir() -> Option<std::path::PathBuf> {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(std::path::PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache")))?;
    Some(base.join("gala-train"))
}

struct Optional {
    subgroup_size_control: bool,
    compute_full_subgroups: bool,
}

fn choose_device(
    instance: &ash::Instance,
    wanted: Option<String>,
) -> Result<(vk::PhysicalDevice, u32, DeviceInfo, Optional)> {
    // SAFETY: plain query.
    let devices = unsafe { instance.enumerate_physical_devices() }.map_err(|e| {
        Error::NoVulkan(format!("enumerating devices failed ({e}); {INSTALL_HINT}"))
    })?;
    if devices.is_empty() {
        return Err(Error::NoVulkan(format!(
            "no Vulkan device found; {INSTALL_HINT}"
        )));
    }
    let wanted = wanted
        .or_else(|| std::env::var("GALA_VK_DEVICE").ok())
        .filter(|s| !s.is_empty());
    let mut candidates = Vec::new();
    let mut names = Vec::new();
    for &pd in &devices {
        // SAFETY: plain query.
        let props = unsafe { instance.get_physical_device_properties(pd) };
        let name = cstr(&props.device_name);
        names.push(name.clone());
        if let Some(w) = &wanted {
            if !name.to_lowercase().contains(&w.to_lowercase()) {
                continue;
            }
        }
        let rank = match props.device_type {
            vk::PhysicalDeviceType::DISCRETE_GPU => 0,
            vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
            vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
            vk::PhysicalDeviceType::CPU => 3,
            _ => 4,
        };
        candidates.push((rank, pd, name));
    }
    if candidates.is_empty() {
        return Err(Error::NoVulkan(format!(
            "GALA_VK_DEVICE={:?} matches none of: {}",
            wanted.unwrap_or_default(),
            names.join(", ")
        )));
    }
    candidates.sort_by_key(|c| c.0);
    let mut reasons = Vec::new();
    for (_, pd, name) in candidates {
        match check_device(instance, pd) {
            Ok(x) => return Ok(x),
            Err(why) => reasons.push(format!("{name}: {why}")),
        }
    }
    Err(Error::NoVulkan(format!(
        "no usable Vulkan device ({})",
        reasons.join("; ")
    )))
}

fn check_device(
    instance: &ash::Instance,
    pd: vk::PhysicalDevice,
) -> std::result::Result<(vk::PhysicalDevice, u32, DeviceInfo, Optional), String> {
    // SAFETY: plain queries on a valid physical device.
    unsafe {
        let props = instance.get_physical_device_properties(pd);
        if props.api_version < vk::API_VERSION_1_3 {
            return Err(format!(
                "Vulkan {}.{} (1.3 needed)",
                vk::api_version_major(props.api_version),
                vk::api_version_minor(props.api_version)
            ));
        }
        let families = instance.get_physical_device_queue_family_properties(pd);
        let (qf, qprops) = families
            .iter()
            .enumerate()
            .filter(|(_, q)| q.queue_flags.contains(vk::QueueFlags::COMPUTE))
            // A compute-only family first: it is the async-compute queue on discrete GPUs,
            // but a graphics family works as well.
            .min_by_key(|(_, q)| q.queue_flags.contains(vk::QueueFlags::GRAPHICS))
            .ok_or("no compute queue")?;
        let exts = instance
            .enumerate_device_extension_properties(pd)
            .map_err(|e| e.to_string())?;
        let has_atomic_ext = exts.iter().any(|e| {
            cstr(&e.extension_name) == ash::ext::shader_atomic_float::NAME.to_string_lossy()
        });

        let mut sg = vk::PhysicalDeviceSubgroupProperties::default();
        let mut sgc = vk::PhysicalDeviceSubgroupSizeControlProperties::default();
        let mut drv = vk::PhysicalDeviceDriverProperties::default();
        let mut p2 = vk::PhysicalDeviceProperties2::default()
            .push_next(&mut sg)
            .push_next(&mut sgc)
            .push_next(&mut drv);
        instance.get_physical_device_properties2(pd, &mut p2);

        let mut f11 = vk::PhysicalDeviceVulkan11Features::default();
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
        let mut f13 = vk::PhysicalDeviceVulkan13Features::default();
        let mut fa = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
        let mut f2 = vk::PhysicalDeviceFeatures2::default()
            .push_next(&mut f11)
            .push_next(&mut f12)
            .push_next(&mut f13);
        if has_atomic_ext {
            f2 = f2.push_next(&mut fa);
        }
        instance.get_physical_device_features2(pd, &mut f2);

        let mut missing = Vec::new();
        if f11.storage_buffer16_bit_access == 0 || f11.uniform_and_storage_buffer16_bit_access == 0
        {
            missing.push("16-bit storage");
        }
        if f12.shader_float16 == 0 {
            missing.push("shaderFloat16");
        }
        if !sg.supported_stages.contains(vk::ShaderStageFlags::COMPUTE) {
            missing.push("subgroups in compute");
        }
        let ops = vk::SubgroupFeatureFlags::BASIC
            | vk::SubgroupFeatureFlags::VOTE
            | vk::SubgroupFeatureFlags::ARITHMETIC
            | vk::SubgroupFeatureFlags::BALLOT
            | vk::SubgroupFeatureFlags::SHUFFLE;
        if !sg.supported_operations.contains(ops) {
            missing.push("subgroup basic/vote/arithmetic/ballot/shuffle");
        }
        if !missing.is_empty() {
            return Err(format!("missing {}", missing.join(", ")));
        }
        let float_atomic_add = has_atomic_ext
            && fa.shader_buffer_float32_atomics != 0
            && fa.shader_buffer_float32_atomic_add != 0;

        let mem = instance.get_physical_device_memory_properties(pd);
        let heaps = &mem.memory_heaps[..mem.memory_heap_count as usize];
        let types = &mem.memory_types[..mem.memory_type_count as usize];
        let device_local_bytes = heaps
            .iter()
            .filter(|h| h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL))
            .map(|h| h.size)
            .max()
            .unwrap_or(0);
        let kind = match props.device_type {
            vk::PhysicalDeviceType::DISCRETE_GPU => DeviceKind::Discrete,
            vk::PhysicalDeviceType::INTEGRATED_GPU => DeviceKind::Integrated,
            vk::PhysicalDeviceType::VIRTUAL_GPU => DeviceKind::Virtual,
            vk::PhysicalDeviceType::CPU => DeviceKind::Cpu,
            _ => DeviceKind::Other,
        };
        // Map device memory directly only where it is the same memory (CPU, integrated):
        // on a discrete GPU, host reads of BAR memory are uncached and slow.
        let unified_memory = kind != DeviceKind::Discrete
            && types.iter().any(|t| {
                t.property_flags.contains(
                    vk::MemoryPropertyFlags::DEVICE_LOCAL
                        | vk::MemoryPropertyFlags::HOST_VISIBLE
                        | vk::MemoryPropertyFlags::HOST_COHERENT,
                )
            });
        let timestamp_period_ns =
            (qprops.timestamp_valid_bits > 0).then_some(props.limits.timestamp_period as f64);
        let info = DeviceInfo {
            name: cstr(&props.device_name),
            driver_name: cstr(&drv.driver_name),
            driver_info: cstr(&drv.driver_info),
            kind,
            vendor_id: props.vendor_id,
            api_version: (
                vk::api_version_major(props.api_version),
                vk::api_version_minor(props.api_version),
                vk::api_version_patch(props.api_version),
            ),
            subgroup_size: sg.subgroup_size,
            subgroup_size_range: (sgc.min_subgroup_size.max(1), sgc.max_subgroup_size.max(1)),
            float_atomic_add,
            timestamp_period_ns,
            max_storage_buffer_range: props.limits.max_storage_buffer_range as u64,
            max_workgroup_count: props.limits.max_compute_work_group_count,
            max_shared_memory: props.limits.max_compute_shared_memory_size,
            device_local_bytes,
            unified_memory,
            memory_budget: device_local_bytes,
        };
        let optional = Optional {
            subgroup_size_control: f13.subgroup_size_control != 0,
            compute_full_subgroups: f13.compute_full_subgroups != 0,
        };
        Ok((pd, qf as u32, info, optional))
    }
}
