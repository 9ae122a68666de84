//! The depth models of Table 3.4 keep the graph form tract runs fast: every downsampling a
//! k = f, stride-f convolution, which tract plans as a matmul over a lazily gathered input,
//! never PixelUnshuffle + 1x1 (planned as MoveAxis copies of whole activations, 31 % of the
//! run: docs/performance.md). A re-export in the slow form fails here, not only in a bench.
//! It holds for tract's own plan, the one CPUs without AVX2 run (`direct_convolutions` off).

use dynamo_contract::{boxed_zeroed, CropTensor};
use dynamo_grasp::onnx::{LoadOptions, OnnxModel};
use dynamo_grasp::scorer::builtin_model;
use dynamo_rt_config::BuiltinModel;
use std::path::Path;

#[test]
fn table_3_4_models_plan_no_block_transposes_in_the_encoder() {
    let t: Box<CropTensor> = boxed_zeroed();
    for which in [
        BuiltinModel::DynamoGrasp,
        BuiltinModel::DynamoGraspMsr,
        BuiltinModel::DynamoGraspNoPenalty,
    ] {
        let (bytes, name) = builtin_model(which);
        let options = LoadOptions {
            threads: 1,
            direct_convolutions: false,
            ..LoadOptions::default()
        };
        let mut model =
            OnnxModel::from_bytes_with(bytes, Path::new(name), &options).expect("model loads");
        let nodes = model.profile(&t, 1).expect("model runs");
        let moves: Vec<&str> = nodes
            .iter()
            .filter(|n| n.op == "MoveAxis")
            .map(|n| n.node.as_str())
            .collect();
        println!("{name}: {} nodes, MoveAxis at {moves:?}", nodes.len());
        let in_encoder: Vec<&&str> = moves
            .iter()
            .filter(|n| n.contains("/stem/") || n.contains("/enc"))
            .collect();
        assert!(
            in_encoder.is_empty(),
            "{name}: the encoder has block transposes {in_encoder:?}"
        );
        // The matmuls (convolutions) are there at all: the filter above looked at real nodes.
        assert!(
            nodes.iter().filter(|n| n.op == "OptMatMul").count() >= 8,
            "{name}: {nodes:?}"
        );
    }
}
