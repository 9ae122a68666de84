//! The direct convolution kernels (`dynamo_grasp::direct_conv`) in the shipped models' plans:
//! which convolutions they take, and that the maps are tract's own plan's within float
//! rounding, on a crop-like tensor (a tilted surface with bumps, a box-shaped mask, colour).

use dynamo_contract::{boxed_zeroed, AffordanceMaps, CropTensor, GRID, GRID_CELLS};
use dynamo_grasp::direct_conv::cpu_supported;
use dynamo_grasp::direct_conv::head::SigmoidFit;
use dynamo_grasp::direct_rows::RowOps;
use dynamo_grasp::onnx::{LoadOptions, OnnxModel};
use dynamo_grasp::scorer::builtin_model;
use dynamo_rt_config::BuiltinModel;
use std::path::Path;

/// x, y, z in metres around a point 0.4 m away, the mask over a box, r g b in [0, 1].
fn crop_like_tensor() -> Box<CropTensor> {
    let mut t: Box<CropTensor> = boxed_zeroed();
    for v in 0..GRID {
        for u in 0..GRID {
            let (x, y) = ((u as f32 - 128.0) * 0.0008, (v as f32 - 128.0) * 0.0008);
            let bump = 0.004 * ((u as f32 * 0.11).sin() * (v as f32 * 0.07).cos());
            let inside = (40..200).contains(&u) && (60..210).contains(&v);
            let cell = v * GRID + u;
            let z = 0.4 + 0.05 * x - 0.03 * y + if inside { bump - 0.02 } else { 0.0 };
            let values = [
                x,
                y,
                z,
                inside as u8 as f32,
                u as f32 / 255.0,
                v as f32 / 255.0,
                0.5,
            ];
            for (channel, value) in values.into_iter().enumerate() {
                t.data[channel * GRID_CELLS + cell] = value;
            }
        }
    }
    t.colour = 1;
    t
}

fn load(which: BuiltinModel, direct: bool) -> OnnxModel {
    let (bytes, name) = builtin_model(which);
    let options = LoadOptions {
        threads: 1,
        direct_convolutions: direct,
        ..LoadOptions::default()
    };
    OnnxModel::from_bytes_with(bytes, Path::new(name), &options).expect("model loads")
}

#[test]
fn the_direct_kernels_give_tracts_maps_on_every_builtin_model() {
    let t = crop_like_tensor();
    let (mut ours, mut theirs) = (
        boxed_zeroed::<AffordanceMaps>(),
        boxed_zeroed::<AffordanceMaps>(),
    );
    for which in [
        BuiltinModel::DynamoGrasp,
        BuiltinModel::DynamoGraspMsr,
        BuiltinModel::DynamoGraspNoPenalty,
        BuiltinModel::DynamoGraspRgb,
        BuiltinModel::GraspOpt,
    ] {
        let (mut direct, mut plain) = (load(which, true), load(which, false));
        assert!(plain.direct_convolutions().replaced.is_empty());
        let replaced = &direct.direct_convolutions().replaced;
        println!("{which:?}: {replaced:?}");
        if !cpu_supported() {
            assert!(replaced.is_empty(), "no AVX2: nothing may be replaced");
            continue;
        }
        if matches!(
            which,
            BuiltinModel::DynamoGrasp
                | BuiltinModel::DynamoGraspMsr
                | BuiltinModel::DynamoGraspNoPenalty
        ) {
            // Table 3.4's architecture: the stem and two downsamplings (patch kernels), four
            // 3x3 convolutions by Winograd (the two undilated at 32x32 and the two dilated at
            // 16x16, phase by phase), the 1x1 head fused with its sigmoid, DepthToSpace and
            // mask (where tract runs a sigmoid kernel the fused head reproduces; else a patch
            // kernel); ReLU after all but the head.
            let count = |kind: &str| replaced.iter().filter(|(_, k)| k == kind).count();
            let fused = SigmoidFit::of_tract().is_some();
            assert_eq!(
                (
                    count("DirectPatchify"),
                    count("DirectConv3x3"),
                    count("DirectWinograd3x3"),
                    count("DirectHead")
                ),
                (3 + usize::from(!fused), 0, 4, usize::from(fused)),
                "{which:?}"
            );
            assert!(
                replaced.iter().any(|(n, _)| n.starts_with("/head/")),
                "{replaced:?}"
            );
            assert_eq!(direct.direct_convolutions().relu_folded, 7, "{which:?}");
        }
        direct.run(&t, &mut ours).expect("runs");
        plain.run(&t, &mut theirs).expect("runs");
        let n = ours.map_count as usize * GRID_CELLS;
        assert_eq!(ours.map_count, theirs.map_count);
        let worst = ours.maps[..n]
            .iter()
            .zip(&theirs.maps[..n])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        println!("{which:?}: largest difference to tract's plan {worst:e}");
        assert!(
            worst <= 1e-4,
            "{which:?}: maps differ from tract's by {worst}"
        );
        // Not trivially equal: the maps carry signal.
        let spread = ours.maps[..GRID_CELLS]
            .iter()
            .fold(0.0f32, |m, v| m.max(*v))
            - ours.maps[..GRID_CELLS]
                .iter()
                .fold(1.0f32, |m, v| m.min(*v));
        assert!(spread > 1e-3, "{which:?}: flat affordance map");
    }
}

#[test]
fn two_threads_give_one_threads_maps_bit_for_bit() {
    // The team splits each convolution into tasks; every output is computed by the same code
    // whichever thread takes it, so the maps may not differ at all.
    let t = crop_like_tensor();
    let (mut one, mut two) = (
        boxed_zeroed::<AffordanceMaps>(),
        boxed_zeroed::<AffordanceMaps>(),
    );
    for which in [
        BuiltinModel::DynamoGrasp,
        BuiltinModel::DynamoGraspRgb,
        BuiltinModel::GraspOpt,
    ] {
        let (bytes, name) = builtin_model(which);
        let load_on = |threads| {
            let options = LoadOptions {
                threads,
                ..LoadOptions::default()
            };
            OnnxModel::from_bytes_with(bytes, Path::new(name), &options).expect("model loads")
        };
        let (mut single, mut pair) = (load_on(1), load_on(2));
        assert_eq!(single.threads(), 1);
        let expected_threads = if cpu_supported() { 2 } else { 1 };
        assert_eq!(pair.threads(), expected_threads, "{which:?}");
        single.run(&t, &mut one).expect("runs");
        // Several runs: the helper parks between them and must be woken each time.
        for _ in 0..5 {
            pair.run(&t, &mut two).expect("runs");
            let n = one.map_count as usize * GRID_CELLS;
            assert!(
                one.maps[..n]
                    .iter()
                    .zip(&two.maps[..n])
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{which:?}: maps on two threads differ"
            );
        }
    }
}

/// The Linformer reference loaded with `options`.
fn linformer(options: LoadOptions) -> OnnxModel {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models/reference/dynamo_grasp_linformer.onnx");
    OnnxModel::load_with(&path, &options).expect("the reference model loads")
}

/// The largest difference between the affordance maps of `a` and `b` on the crop-like tensor.
fn largest_difference(a: &mut OnnxModel, b: &mut OnnxModel) -> f32 {
    let t = crop_like_tensor();
    let (mut ours, mut theirs) = (
        boxed_zeroed::<AffordanceMaps>(),
        boxed_zeroed::<AffordanceMaps>(),
    );
    a.run(&t, &mut ours).expect("runs");
    b.run(&t, &mut theirs).expect("runs");
    let spread = ours.maps[..GRID_CELLS]
        .iter()
        .fold(0.0f32, |m, v| m.max(*v))
        - ours.maps[..GRID_CELLS]
            .iter()
            .fold(1.0f32, |m, v| m.min(*v));
    assert!(spread > 1e-3, "flat affordance map");
    ours.maps[..GRID_CELLS]
        .iter()
        .zip(&theirs.maps[..GRID_CELLS])
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

#[test]
fn the_direct_row_kernels_give_tracts_maps_on_the_linformer_reference() {
    // The reference model's attention (12 softmax nodes over rows of 64 scores) and its 27
    // layer norms.
    let load = |direct_rows| {
        linformer(LoadOptions {
            direct_rows,
            ..LoadOptions::default()
        })
    };
    let (mut ours, mut theirs) = (load(true), load(false));
    assert_eq!(theirs.direct_row_ops(), RowOps::default());
    let expected = if cpu_supported() {
        RowOps {
            softmax: 12,
            layer_norm: 27,
        }
    } else {
        RowOps::default()
    };
    assert_eq!(ours.direct_row_ops(), expected);
    let worst = largest_difference(&mut ours, &mut theirs);
    println!("Linformer: largest difference to tract's row ops {worst:e}");
    assert!(worst <= 1e-4, "maps differ by {worst}");
}

#[test]
fn the_direct_deconvolutions_give_tracts_maps_on_the_linformer_reference() {
    // The reference model's decoder: three transposed 3x3 stride-2 convolutions, 1 -> 64 and
    // 64 -> 32 with batch norm and ReLU, 32 -> 1 (by the narrow path): all three the kernel's.
    let load = |direct_convolutions| {
        linformer(LoadOptions {
            direct_convolutions,
            ..LoadOptions::default()
        })
    };
    let (mut ours, mut theirs) = (load(true), load(false));
    let replaced = &ours.direct_convolutions().replaced;
    println!("Linformer: {replaced:?}");
    if cpu_supported() {
        let deconvs: Vec<&str> = replaced
            .iter()
            .filter(|(_, k)| k == "DirectDeconv3x3s2")
            .map(|(n, _)| n.as_str())
            .collect();
        assert_eq!(deconvs.len(), 3, "{replaced:?}");
        assert!(
            deconvs.iter().all(|n| n.starts_with("/decoder/decoder.")),
            "{deconvs:?}"
        );
        assert_eq!(ours.direct_convolutions().relu_folded, 2, "{replaced:?}");
    } else {
        assert!(replaced.is_empty());
    }
    let worst = largest_difference(&mut ours, &mut theirs);
    println!("Linformer: largest difference to tract's deconvolutions {worst:e}");
    assert!(worst <= 1e-4, "maps differ by {worst}");
}
