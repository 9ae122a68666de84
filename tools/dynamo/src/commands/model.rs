//! `dynamo model`: ONNX model tools.

use crate::cli::{bad_input, read_input};
use anyhow::{anyhow, Context, Result};
use clap::{Args, Subcommand};
use dynamo_io::npy::write_npy_f32;
use dynamo_pipeline::frames::*;
use std::path::PathBuf;
use std::process::ExitCode;

/// `dynamo model ...`
#[derive(Subcommand)]
pub enum ModelCommand {
    /// The model's maps under tract for crop tensors (.npy), e.g. to check an export.
    Run(ModelRunArgs),
}

/// `dynamo model ...`
pub fn model(cmd: ModelCommand) -> Result<ExitCode> {
    match cmd {
        ModelCommand::Run(a) => model_run(a),
    }
}

/// `dynamo model run`: the model's output under tract for saved crop tensors.
#[derive(Args)]
pub struct ModelRunArgs {
    /// ONNX model (validated as at pipeline start-up).
    #[arg(long)]
    model: PathBuf,
    /// Crop tensors, float32 .npy of shape (4, 256, 256) or (1, 4, 256, 256).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Directory for the outputs (`<input stem>.out.npy`, shape (maps, 256, 256)).
    #[arg(long)]
    out_dir: PathBuf,
    /// Threads for tract's matmuls.
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

/// `dynamo model run`
pub fn model_run(a: ModelRunArgs) -> Result<ExitCode> {
    let mut model = dynamo_grasp::onnx::OnnxModel::load_with_threads(&a.model, a.threads)?;
    std::fs::create_dir_all(&a.out_dir)
        .with_context(|| format!("creating {}", a.out_dir.display()))?;
    let mut t = boxed_zeroed::<CropTensor>();
    let mut out = boxed_zeroed::<AffordanceMaps>();
    for p in &a.inputs {
        let (shape, data) = read_input(dynamo_io::npy::read_npy_f32(p))?;
        let n: u64 = shape.iter().product();
        let want = model.input_channels() * GRID_CELLS;
        if n as usize != want || data.len() != n as usize {
            let c = model.input_channels();
            return bad_input(format!(
                "{}: shape {shape:?}; the model takes ({c}, 256, 256) or (1, {c}, 256, 256) float32",
                p.display()
            ));
        }
        t.data[..want].copy_from_slice(&data);
        t.colour = (model.input_channels() == TENSOR_CHANNELS_RGB) as u32;
        model
            .run(&t, &mut out)
            .map_err(|r| anyhow!("{}: inference failed ({r:?})", p.display()))?;
        let maps = model.map_count();
        let stem = p.file_stem().unwrap_or_default().to_string_lossy();
        let stem = stem.trim_end_matches(".input");
        let dst = a.out_dir.join(format!("{stem}.out.npy"));
        write_npy_f32(
            &dst,
            &[maps as u64, GRID as u64, GRID as u64],
            &out.maps[..maps * GRID_CELLS],
        )
        .map_err(|e| anyhow!("{e}"))?;
    }
    println!("{} outputs in {}", a.inputs.len(), a.out_dir.display());
    Ok(ExitCode::SUCCESS)
}
