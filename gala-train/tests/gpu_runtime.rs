//! The Vulkan runtime on whatever device this machine has (lavapipe in CI): buffers,
//! dispatches against CPU twins, subgroup/f16 support, timestamps, every embedded module
//! through spirv-val. Skips without a device unless GALA_REQUIRE_VULKAN=1.

use gala_train::gpu::{self, shaders};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Saxpy {
    n: u32,
    a: f32,
}

fn require() -> bool {
    std::env::var("GALA_REQUIRE_VULKAN").is_ok_and(|v| v == "1")
}

#[test]
fn saxpy_matches_cpu_exactly() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    // Not a multiple of the workgroup, and a 2-D grid (> 65535 workgroups of 64).
    for n in [1usize, 63, 65, 1000, 65535 * 64 + 77] {
        let x: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
        let y: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
        let a = 1.75f32;
        let bx = ctx.upload(&x).unwrap();
        // One spare element past n must stay untouched.
        let mut y1 = y.clone();
        y1.push(42.0);
        let by = ctx.upload(&y1).unwrap();
        let k = ctx.kernel::<Saxpy>(shaders::SAXPY, "main", 2).unwrap();
        let mut rec = ctx.record().unwrap();
        rec.timestamp("start");
        rec.dispatch(
            &k,
            &[bx.bind(), by.bind()],
            &Saxpy { n: n as u32, a },
            gpu::groups_for(n as u32, 64),
        )
        .unwrap();
        rec.timestamp("end");
        let t = rec.submit_wait().unwrap();
        let got = by.read(&ctx).unwrap();
        for i in 0..n {
            // Vulkan's fma may be fused or not (its precision is that of mul + add):
            // either rounding is exact here, nothing else is.
            let fused = a.mul_add(x[i], y[i]);
            let split = a * x[i] + y[i];
            assert!(
                got[i] == fused || got[i] == split,
                "i={i} n={n}: {}",
                got[i]
            );
        }
        assert_eq!(got[n], 42.0);
        if ctx.info().timestamp_period_ns.is_some() {
            assert_eq!(t.marks.len(), 2);
            assert!(t.total() >= 0.0);
        }
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn chained_dispatches_see_each_other() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let n = 10_000usize;
    let x = ctx.upload(&vec![1.0f32; n]).unwrap();
    let y = ctx.buffer::<f32>(n).unwrap();
    let k = ctx.kernel::<Saxpy>(shaders::SAXPY, "main", 2).unwrap();
    let mut rec = ctx.record().unwrap();
    // y = 0; 100 times y += 2·x: each dispatch reads the previous one's result.
    for _ in 0..100 {
        rec.dispatch(
            &k,
            &[x.bind(), y.bind()],
            &Saxpy {
                n: n as u32,
                a: 2.0,
            },
            gpu::groups_for(n as u32, 64),
        )
        .unwrap();
    }
    rec.submit_wait().unwrap();
    assert!(y.read(&ctx).unwrap().iter().all(|&v| v == 200.0));
    gpu::assert_clean(&ctx);
}

#[test]
fn buffer_helpers_round_trip() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let data: Vec<u32> = (0..1001).collect();
    let b = ctx.upload(&data).unwrap();
    assert_eq!(b.read(&ctx).unwrap(), data);
    assert_eq!(b.read_range(&ctx, 10, 5).unwrap(), vec![10, 11, 12, 13, 14]);
    b.write_at(&ctx, 3, &[7, 7]).unwrap();
    assert_eq!(b.read_range(&ctx, 2, 4).unwrap(), vec![2, 7, 7, 5]);
    assert!(b.write_at(&ctx, 1000, &[1, 2]).is_err());
    assert!(b.read_range(&ctx, 999, 3).is_err());
    b.fill_u32(&ctx, 0xdead_beef).unwrap();
    assert!(b.read(&ctx).unwrap().iter().all(|&v| v == 0xdead_beef));
    b.zero(&ctx).unwrap();
    assert!(b.read(&ctx).unwrap().iter().all(|&v| v == 0));
    // Copies and fills inside a recording.
    let c = ctx.buffer::<u32>(1001).unwrap();
    b.write(&ctx, &data).unwrap();
    let mut rec = ctx.record().unwrap();
    rec.copy(&b, &c).unwrap();
    rec.fill(&b, 5);
    rec.submit_wait().unwrap();
    assert_eq!(c.read(&ctx).unwrap(), data);
    assert!(b.read(&ctx).unwrap().iter().all(|&v| v == 5));
    let empty = ctx.buffer::<f32>(0).unwrap();
    assert!(empty.read(&ctx).unwrap().is_empty());
    let (now, peak) = ctx.memory_used();
    assert!(now > 0 && peak >= now);
    // Wrong binding count or push size is an error, not UB.
    let k = ctx.kernel::<Saxpy>(shaders::SAXPY, "main", 2).unwrap();
    let f = ctx.buffer::<f32>(4).unwrap();
    let mut rec = ctx.record().unwrap();
    assert!(rec
        .dispatch(&k, &[f.bind()], &Saxpy { n: 4, a: 1.0 }, [1, 1, 1])
        .is_err());
    assert!(rec
        .dispatch(&k, &[f.bind(), f.bind()], &0u32, [1, 1, 1])
        .is_err());
    drop(rec);
    assert!(ctx.kernel::<u32>(shaders::SAXPY, "main", 2).is_err());
    gpu::assert_clean(&ctx);
}

#[test]
fn subgroup_ops_and_f16_storage_work() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let info = ctx.info().clone();
    let out = ctx.buffer::<u32>(64 * 4).unwrap();
    let halves: Vec<half::f16> = (0..64)
        .map(|i| half::f16::from_f32(i as f32 * 0.5))
        .collect();
    let h = ctx.upload(&halves).unwrap();
    let k = ctx
        .kernel::<()>(shaders::SUBGROUP_PROBE, "main", 2)
        .unwrap();
    let mut rec = ctx.record().unwrap();
    rec.dispatch(&k, &[out.bind(), h.bind()], &(), [1, 1, 1])
        .unwrap();
    rec.submit_wait().unwrap();
    let o = out.read(&ctx).unwrap();
    let sg = o[0];
    assert!(
        sg >= info.subgroup_size_range.0 && sg <= info.subgroup_size_range.1,
        "{sg}"
    );
    for lane in 0..64usize {
        let size = o[lane * 4];
        assert_eq!(size, sg);
        // A 64-lane workgroup holds whole subgroups when size ≤ 64.
        if sg <= 64 {
            assert_eq!(o[lane * 4 + 1], sg, "subgroupAdd(1)");
            assert_eq!(o[lane * 4 + 2], sg, "ballot popcount");
            let id = lane as u32 % sg;
            assert_eq!(o[lane * 4 + 3], (id + 1) % sg, "shuffle");
        }
    }
    let got = h.read(&ctx).unwrap();
    for (i, v) in got.iter().enumerate() {
        assert_eq!(v.to_f32(), i as f32);
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn every_embedded_module_passes_spirv_val() {
    let have = std::process::Command::new("spirv-val")
        .arg("--version")
        .output()
        .is_ok();
    if !have {
        assert!(
            !require(),
            "GALA_REQUIRE_VULKAN=1 but spirv-val is not installed"
        );
        eprintln!("skipping: spirv-val not installed (apt-get install spirv-tools)");
        return;
    }
    assert!(!shaders::ALL.is_empty());
    let dir = std::env::temp_dir().join(format!("gala-spv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, words) in shaders::ALL {
        let path = dir.join(format!("{name}.spv"));
        std::fs::write(&path, bytemuck::cast_slice::<u32, u8>(words)).unwrap();
        let out = std::process::Command::new("spirv-val")
            .args(["--target-env", "vulkan1.3"])
            .arg(&path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{name}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn validation_messages_are_captured() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    use ash::vk;
    // Size 0 violates VUID-VkBufferCreateInfo-size-00912: the layer must report it.
    let ci = vk::BufferCreateInfo::default()
        .size(0)
        .usage(vk::BufferUsageFlags::STORAGE_BUFFER);
    // SAFETY: deliberately invalid create info; the buffer (if any) is destroyed at once.
    unsafe {
        if let Ok(b) = ctx.device().create_buffer(&ci, None) {
            ctx.device().destroy_buffer(b, None);
        }
    }
    let msgs = ctx.take_validation_messages();
    assert!(msgs.iter().any(|m| m.contains("00912")), "{msgs:?}");
    gpu::assert_clean(&ctx);
}

#[test]
fn device_choice_by_name_and_pipeline_cache_on_disk() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let name = ctx.info().name.clone();
    let k = ctx.kernel::<Saxpy>(shaders::SAXPY, "main", 2).unwrap();
    drop(k);
    drop(ctx);
    // test_context pointed XDG_CACHE_HOME at a private directory; dropping the context
    // saved the driver's pipeline cache there.
    let cache =
        std::path::PathBuf::from(std::env::var_os("XDG_CACHE_HOME").unwrap()).join("gala-train");
    let saved = std::fs::read_dir(&cache)
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| e.file_name().to_string_lossy().starts_with("pipelines-"));
    assert!(saved, "no pipeline cache in {}", cache.display());
    // A substring of the device's name picks it; a name that matches nothing is a
    // NoVulkan error listing what exists.
    let sub: String = name.chars().take(4).collect();
    let opts = gpu::ContextOptions {
        validation: true,
        device: Some(sub.to_lowercase()),
        ..Default::default()
    };
    let ctx = gpu::Context::with_options(&opts).unwrap();
    assert_eq!(ctx.info().name, name);
    gpu::assert_clean(&ctx);
    let opts = gpu::ContextOptions {
        device: Some("no-such-device-xyz".into()),
        ..Default::default()
    };
    match gpu::Context::with_options(&opts) {
        Err(gala_train::Error::NoVulkan(m)) => assert!(m.contains(&name), "{m}"),
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a device matched no-such-device-xyz"),
    }
}
