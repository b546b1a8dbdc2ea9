//! Adapter choice, device creation and the plumbing the GPU stages share
//! (buffers, readback, error capture). Nothing here prints: callers log
//! [`GpuContext::describe`] or [`list_adapters`] themselves.
//!
//! Layer: kernels. May import std, wgpu and pollster; nothing from the
//! crate's other modules.

use std::collections::HashMap;
use std::sync::{mpsc, Mutex};

/// Which adapters the caller accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    /// A hardware adapter if there is one; `None` when only a software
    /// rasteriser (llvmpipe/lavapipe) exists, since rayon beats it.
    Auto,
    /// Any adapter, software ones included; an error if there is none.
    Gpu,
}

/// Errors of the GPU path.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("no GPU adapter found")]
    NoAdapter,
    #[error("could not open a device on {adapter}: {source}")]
    RequestDevice {
        adapter: String,
        source: wgpu::RequestDeviceError,
    },
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("does not fit the device: {0}")]
    TooLarge(String),
    #[error("GPU device error: {0}")]
    Device(String),
    #[error("GPU readback failed: {0}")]
    Readback(String),
}

/// What an adapter is, for logs and benchmark reports.
#[derive(Debug, Clone, PartialEq)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: wgpu::Backend,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    /// Largest storage buffer one binding may cover, in bytes.
    pub max_storage_binding_size: u64,
    pub max_buffer_size: u64,
}

impl AdapterSummary {
    fn from_adapter(adapter: &wgpu::Adapter) -> Self {
        let info = adapter.get_info();
        let limits = adapter.limits();
        AdapterSummary {
            name: info.name,
            backend: info.backend,
            device_type: info.device_type,
            driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
            max_storage_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
        }
    }

    /// A software rasteriser running on the CPU.
    pub fn is_software(&self) -> bool {
        self.device_type == wgpu::DeviceType::Cpu
    }

    /// One line for logs; a CPU adapter is never called a GPU.
    pub fn describe(&self) -> String {
        let kind = match self.device_type {
            wgpu::DeviceType::DiscreteGpu => "discrete GPU",
            wgpu::DeviceType::IntegratedGpu => "integrated GPU",
            wgpu::DeviceType::VirtualGpu => "virtual GPU",
            wgpu::DeviceType::Cpu => "software adapter on the CPU",
            wgpu::DeviceType::Other => "adapter of unknown type",
        };
        let driver = if self.driver.is_empty() {
            String::new()
        } else {
            format!(", driver {}", self.driver)
        };
        format!(
            "{} ({kind}, {:?}{driver}, max storage binding {} MiB)",
            self.name,
            self.backend,
            self.max_storage_binding_size >> 20
        )
    }

    /// Preference order: discrete, integrated, virtual, unknown, software;
    /// native backends before GL.
    fn rank(&self) -> (u8, u8) {
        let kind = match self.device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::Cpu => 4,
        };
        let backend = match self.backend {
            wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
            _ => 1,
        };
        (kind, backend)
    }
}

/// Native backends unless `WGPU_BACKEND` asks otherwise: GL adds no compute
/// adapter worth having and its probing is noisy without a display.
fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    wgpu::Instance::new(desc)
}

fn enumerate(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
}

/// Every adapter wgpu sees (honouring `WGPU_BACKEND` and friends), for diagnostics.
pub fn list_adapters() -> Vec<AdapterSummary> {
    enumerate(&instance())
        .iter()
        .map(AdapterSummary::from_adapter)
        .collect()
}

/// An open device and queue, with what the stages need to size their buffers.
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    summary: AdapterSummary,
    limits: wgpu::Limits,
    kernels: Mutex<HashMap<&'static str, Kernel>>,
}

/// Compiled entry points of one shader and their bind group layout.
#[derive(Clone)]
pub(crate) struct Kernel {
    pub(crate) layout: wgpu::BindGroupLayout,
    pub(crate) pipelines: Vec<wgpu::ComputePipeline>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.summary)
            .finish_non_exhaustive()
    }
}

impl GpuContext {
    /// Opens the best adapter allowed by `choice`; `Ok(None)` when `Auto`
    /// finds only a software adapter or none at all.
    pub fn new(choice: DeviceChoice) -> Result<Option<GpuContext>, GpuError> {
        let instance = instance();
        let best = enumerate(&instance)
            .into_iter()
            .map(|a| {
                let s = AdapterSummary::from_adapter(&a);
                (s.rank(), a, s)
            })
            .min_by_key(|(rank, _, _)| *rank);
        let Some((_, adapter, summary)) = best else {
            return match choice {
                DeviceChoice::Auto => Ok(None),
                DeviceChoice::Gpu => Err(GpuError::NoAdapter),
            };
        };
        if choice == DeviceChoice::Auto && summary.is_software() {
            return Ok(None);
        }
        let limits = adapter.limits();
        let desc = wgpu::DeviceDescriptor {
            label: Some("fleetgeom"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        };
        let (device, queue) =
            pollster::block_on(adapter.request_device(&desc)).map_err(|source| GpuError::RequestDevice {
                adapter: summary.describe(),
                source,
            })?;
        Ok(Some(GpuContext {
            device,
            queue,
            summary,
            limits,
            kernels: Mutex::new(HashMap::new()),
        }))
    }

    pub fn adapter(&self) -> &AdapterSummary {
        &self.summary
    }

    pub fn adapter_name(&self) -> &str {
        &self.summary.name
    }

    pub fn backend(&self) -> wgpu::Backend {
        self.summary.backend
    }

    pub fn device_type(&self) -> wgpu::DeviceType {
        self.summary.device_type
    }

    pub fn is_software(&self) -> bool {
        self.summary.is_software()
    }

    pub fn describe(&self) -> String {
        self.summary.describe()
    }

    /// Largest storage buffer one binding may cover, in bytes.
    pub fn max_storage_binding_size(&self) -> u64 {
        self.limits.max_storage_buffer_binding_size
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    /// Largest buffer a stage may bind, capped by `cap` (bytes) when given;
    /// stages stream anything larger through buffers of this size.
    pub(crate) fn buffer_budget(&self, cap: Option<u64>) -> u64 {
        let device = self
            .limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size);
        let budget = cap.map_or(device.min(DEFAULT_BUFFER_CAP), |c| c.min(device));
        budget & !3
    }

    pub(crate) fn max_groups(&self) -> u32 {
        self.limits.max_compute_workgroups_per_dimension.max(1)
    }

    /// Runs `f` with device errors captured, so that a validation or
    /// out-of-memory error becomes a [`GpuError`] instead of a panic.
    pub(crate) fn capture<T>(&self, f: impl FnOnce() -> Result<T, GpuError>) -> Result<T, GpuError> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let out = f();
        let e_internal = pollster::block_on(internal.pop());
        let e_validation = pollster::block_on(validation.pop());
        let e_oom = pollster::block_on(oom.pop());
        if let Some(e) = e_oom.or(e_validation).or(e_internal) {
            return Err(GpuError::Device(e.to_string()));
        }
        out
    }

    pub(crate) fn storage_buffer(&self, label: &str, bytes: u64, writable: bool) -> wgpu::Buffer {
        let mut usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        if writable {
            usage |= wgpu::BufferUsages::COPY_SRC;
        }
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: padded(bytes),
            usage,
            mapped_at_creation: false,
        })
    }

    pub(crate) fn uniform_buffer(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: padded(bytes),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    pub(crate) fn staging_buffer(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: padded(bytes),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    pub(crate) fn write<T: bytemuck::Pod>(&self, buffer: &wgpu::Buffer, data: &[T]) {
        if !data.is_empty() {
            self.queue.write_buffer(buffer, 0, bytemuck::cast_slice(data));
        }
    }

    pub(crate) fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Device(e.to_string()))
    }

    /// Reads the first `floats` values of a mapped-readable buffer.
    pub(crate) fn read_f32(&self, staging: &wgpu::Buffer, floats: usize) -> Result<Vec<f32>, GpuError> {
        if floats == 0 {
            return Ok(Vec::new());
        }
        let slice = staging.slice(..(floats as u64) * 4);
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            // The receiver outlives the poll below; a failed send only means
            // the caller already gave up.
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|e| GpuError::Readback(e.to_string()))?
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        let out = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| GpuError::Readback(e.to_string()))?;
            view.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        };
        staging.unmap();
        Ok(out)
    }

    /// The pipelines of `entries` in `source` (compiled once per context and
    /// cached under `name`) over one uniform at binding 0 and `storage`
    /// storage buffers after it, read-only unless listed in `writable`.
    pub(crate) fn kernel(
        &self,
        name: &'static str,
        source: &str,
        storage: usize,
        writable: &[usize],
        entries: &[&str],
    ) -> Kernel {
        let mut cache = self.kernels.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(k) = cache.get(name) {
            return k.clone();
        }
        let (layout, pipeline_layout) = self.layout(name, storage, writable);
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let pipelines = entries
            .iter()
            .map(|entry| {
                self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(name),
                    layout: Some(&pipeline_layout),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .collect();
        let k = Kernel { layout, pipelines };
        cache.insert(name, k.clone());
        k
    }

    /// A bind group layout of storage buffers (read-only unless listed in
    /// `writable`) after one uniform at binding 0, and its pipeline layout.
    fn layout(&self, label: &str, storage: usize, writable: &[usize]) -> (wgpu::BindGroupLayout, wgpu::PipelineLayout) {
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for k in 1..=storage {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: k as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: !writable.contains(&k),
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let bgl = self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(label),
            entries: &entries,
        });
        let pl = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(label),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        (bgl, pl)
    }

    pub(crate) fn bind_group(&self, layout: &wgpu::BindGroupLayout, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(k, b)| wgpu::BindGroupEntry {
                binding: k as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout,
            entries: &entries,
        })
    }
}

/// Default cap on one buffer: large enough to keep a big GPU busy per
/// dispatch, small enough that a stage's few buffers stay well under 1 GiB.
const DEFAULT_BUFFER_CAP: u64 = 256 << 20;

/// The buffer budget a CPU twin plans with: `cap` (bytes) or the default
/// cap standing in for a device's binding limit, whole floats, as
/// [`GpuContext::buffer_budget`] gives on a device with larger limits.
pub(crate) fn twin_buffer_budget(cap: Option<u64>) -> u64 {
    cap.unwrap_or(DEFAULT_BUFFER_CAP) & !3
}

/// Buffers are never empty and always a multiple of 16 bytes (uniform rules).
fn padded(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(16) * 16
}

/// Workgroup count for `items` items of `per_group` each, capped at the
/// dispatch limit (shaders loop over the rest).
pub(crate) fn groups(items: u64, per_group: u64, max: u32) -> u32 {
    items.div_ceil(per_group).clamp(1, max as u64) as u32
}

/// The context GPU tests use: any adapter (lavapipe included); without one
/// the test is skipped with a notice, unless `FLEETGEOM_REQUIRE_GPU=1`.
#[cfg(test)]
pub(crate) fn test_context() -> Option<GpuContext> {
    let required = std::env::var("FLEETGEOM_REQUIRE_GPU").is_ok_and(|v| v == "1");
    match GpuContext::new(DeviceChoice::Gpu) {
        Ok(Some(ctx)) => Some(ctx),
        Ok(None) | Err(GpuError::NoAdapter) => {
            assert!(!required, "FLEETGEOM_REQUIRE_GPU=1 but no GPU adapter");
            eprintln!("skipping: no GPU adapter");
            None
        }
        Err(e) => {
            assert!(!required, "FLEETGEOM_REQUIRE_GPU=1 but {e}");
            eprintln!("skipping: no GPU adapter ({e})");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn describe_never_calls_a_cpu_adapter_a_gpu() {
        let s = AdapterSummary {
            name: "llvmpipe (LLVM 15.0.6, 256 bits)".into(),
            backend: wgpu::Backend::Vulkan,
            device_type: wgpu::DeviceType::Cpu,
            driver: "llvmpipe".into(),
            max_storage_binding_size: 128 << 20,
            max_buffer_size: 1 << 31,
        };
        let d = s.describe();
        assert!(!d.contains("GPU"), "{d}");
        assert!(d.contains("128 MiB"), "{d}");
        let hw = AdapterSummary {
            device_type: wgpu::DeviceType::DiscreteGpu,
            ..s.clone()
        };
        assert!(hw.describe().contains("discrete GPU"));
        assert!(hw.rank() < s.rank());
    }

    #[test]
    fn auto_refuses_software_adapters_and_gpu_accepts_them() {
        let adapters = list_adapters();
        let auto = GpuContext::new(DeviceChoice::Auto).expect("auto never errors for lack of GPU");
        let has_hw = adapters.iter().any(|a| !a.is_software());
        assert_eq!(auto.is_some(), has_hw, "{adapters:?}");
        if let Some(ctx) = test_context() {
            assert!(ctx.adapter().max_storage_binding_size > 0);
            assert_eq!(ctx.is_software(), !has_hw);
            assert!(ctx.buffer_budget(Some(1001)) == 1000);
        }
    }

    #[test]
    fn padding_and_group_counts() {
        assert_eq!(padded(0), 16);
        assert_eq!(padded(17), 32);
        assert_eq!(groups(0, 256, 65535), 1);
        assert_eq!(groups(257, 256, 65535), 2);
        assert_eq!(groups(1 << 40, 256, 65535), 65535);
    }
}
