//! `cstr-cli eval`: run the model over a benchmark folder and report EPE, 3-px error, KITTI D1
//! and occlusion IoU per image and in total (see `cstr_core::metrics` for the definitions).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use cstr_core::formats::{GroundTruth, check_writable, kitti, middlebury, pfm, png, sintel, write_atomic};
use cstr_core::load_image;
use cstr_core::metrics::{self, Metrics};
use serde_json::json;

use super::ModelArgs;
use crate::failure::{bad_input, one_line};
use crate::progress;
use cstr_core::batch::pairs::{self, Pair};

const EXAMPLES: &str = "\
Examples:
  cstr-cli eval --weights cstr.safetensors --dataset kitti2015 KITTI_2015/training
  cstr-cli eval --weights cstr.safetensors --dataset middlebury MIDDLEBURY_2014/trainingQ --json mb.json
  cstr-cli eval --weights cstr.safetensors --dataset sceneflow SCENE_FLOW --limit 10
  cstr-cli eval --weights cstr.safetensors --dataset sintel MPI-Sintel-stereo/training

Layouts: kitti2015 = image_2/, image_3/, disp_occ_0/ (and disp_noc_0/ for occlusion, if present);
middlebury = scene folders with im0.png, im1.png, disp0GT.pfm, mask0nocc.png;
sceneflow = RGB_cleanpass/left|right/*.png, disparity/left/*.pfm, occlusion/left/*.png;
sintel = clean_left|clean_right (or final_*)/SCENE/*.png, disparities/SCENE/*.png, occlusions/SCENE/*.png.
EPE and IoU are averaged over images; 3-px and D1 rates pool all evaluated pixels.";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Dataset {
    Kitti2015,
    Middlebury,
    Sceneflow,
    Sintel,
}

#[derive(Args, Debug)]
#[command(about = "Evaluate on a benchmark folder (EPE, 3-px error, D1, occlusion IoU)", after_help = EXAMPLES)]
pub struct EvalArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[arg(long, value_enum)]
    pub dataset: Dataset,
    /// Benchmark folder
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Also write per-image and total metrics as JSON
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Evaluate only the first N images (by name)
    #[arg(long, value_name = "N")]
    pub limit: Option<usize>,
}

/// A pair and where its ground truth lives.
struct Sample {
    pair: Pair,
    disparity: PathBuf,
    /// KITTI: `disp_noc_0`; Middlebury: `mask0nocc.png`; Scene Flow: `occlusion/left`.
    occlusion: Option<PathBuf>,
}

/// Ground truth of one sample: disparity with validity, and which valid pixels are occluded.
struct Truth {
    gt: GroundTruth,
    occluded: Option<Vec<bool>>,
}

fn existing(path: PathBuf) -> Option<PathBuf> {
    path.is_file().then_some(path)
}

fn kitti_samples(dir: &Path) -> Result<Vec<Sample>> {
    let root = if dir.join("image_2").is_dir() { dir.to_path_buf() } else { dir.join("training") };
    if !root.join("disp_occ_0").is_dir() {
        bad_input!("{}: not a KITTI 2015 folder (no image_2/ and disp_occ_0/)", dir.display());
    }
    let pairs = pairs::match_folders(&root.join("image_2"), &root.join("image_3"))?;
    Ok(pairs
        .into_iter()
        .filter_map(|pair| {
            let file = pair.left.file_name()?.to_owned();
            Some(Sample {
                disparity: existing(root.join("disp_occ_0").join(&file))?,
                occlusion: existing(root.join("disp_noc_0").join(&file)),
                pair,
            })
        })
        .collect())
}

/// Middlebury scene folders at most two levels below `dir` (or `dir` itself).
fn middlebury_samples(dir: &Path) -> Result<Vec<Sample>> {
    fn visit(dir: &Path, depth: usize, found: &mut Vec<Sample>) {
        let files = ["im0.png", "im1.png", "disp0GT.pfm"].map(|f| dir.join(f));
        if files.iter().all(|f| f.is_file()) {
            let [left, right, disparity] = files;
            let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            found.push(Sample {
                pair: Pair { name, left, right },
                disparity,
                occlusion: existing(dir.join("mask0nocc.png")),
            });
        } else if depth > 0
            && let Ok(entries) = std::fs::read_dir(dir)
        {
            for entry in entries.flatten().filter(|e| e.path().is_dir()) {
                visit(&entry.path(), depth - 1, found);
            }
        }
    }
    let mut found = Vec::new();
    visit(dir, 2, &mut found);
    Ok(found)
}

fn sceneflow_samples(dir: &Path) -> Result<Vec<Sample>> {
    let Some(images) = ["RGB_cleanpass", "RGB_finalpass"].into_iter().map(|d| dir.join(d)).find(|d| d.is_dir()) else {
        bad_input!("{}: not a Scene Flow folder (no RGB_cleanpass/ or RGB_finalpass/)", dir.display());
    };
    let pairs = pairs::match_folders(&images.join("left"), &images.join("right"))?;
    Ok(pairs
        .into_iter()
        .filter_map(|pair| {
            let name = pair.name.clone();
            Some(Sample {
                disparity: existing(dir.join("disparity/left").join(format!("{name}.pfm")))?,
                occlusion: existing(dir.join("occlusion/left").join(format!("{name}.png"))),
                pair,
            })
        })
        .collect())
}

fn subfolders(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|entries| entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect())
        .unwrap_or_default();
    found.sort();
    found
}

/// MPI Sintel stereo: one folder per scene in each of the image, disparity and occlusion trees.
fn sintel_samples(dir: &Path) -> Result<Vec<Sample>> {
    let root = if dir.join("disparities").is_dir() { dir.to_path_buf() } else { dir.join("training") };
    let Some(pass) = ["clean", "final"].into_iter().find(|p| root.join(format!("{p}_left")).is_dir()) else {
        bad_input!("{}: not a Sintel stereo folder (no clean_left/ or final_left/)", dir.display());
    };
    let mut found = Vec::new();
    for scene_dir in subfolders(&root.join(format!("{pass}_left"))) {
        let scene = scene_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let right = root.join(format!("{pass}_right")).join(&scene);
        for mut pair in pairs::match_folders(&scene_dir, &right)? {
            let Some(file) = pair.left.file_name().map(|f| f.to_owned()) else { continue };
            let Some(disparity) = existing(root.join("disparities").join(&scene).join(&file)) else { continue };
            let occlusion = existing(root.join("occlusions").join(&scene).join(&file));
            pair.name = format!("{scene}/{}", pair.name);
            found.push(Sample { pair, disparity, occlusion });
        }
    }
    Ok(found)
}

fn samples(dataset: Dataset, dir: &Path) -> Result<Vec<Sample>> {
    if !dir.is_dir() {
        bad_input!("{}: not a folder", dir.display());
    }
    let mut found = match dataset {
        Dataset::Kitti2015 => kitti_samples(dir)?,
        Dataset::Middlebury => middlebury_samples(dir)?,
        Dataset::Sceneflow => sceneflow_samples(dir)?,
        Dataset::Sintel => sintel_samples(dir)?,
    };
    if found.is_empty() {
        bad_input!("{}: no images with ground truth found for {dataset:?}", dir.display());
    }
    found.sort_by(|a, b| a.pair.name.cmp(&b.pair.name));
    Ok(found)
}

fn check_size(path: &Path, (w, h): (usize, usize), (want_w, want_h): (usize, usize)) -> Result<()> {
    if (w, h) != (want_w, want_h) {
        bad_input!("{}: ground truth is {w}x{h} but the images are {want_w}x{want_h}", path.display());
    }
    Ok(())
}

fn read_truth(dataset: Dataset, sample: &Sample, size: (usize, usize)) -> Result<Truth> {
    let mut gt = match dataset {
        Dataset::Kitti2015 => kitti::read_disparity(&sample.disparity)?,
        Dataset::Middlebury => middlebury::read_ground_truth(&sample.disparity)?,
        Dataset::Sceneflow | Dataset::Sintel => {
            let map = match dataset {
                Dataset::Sintel => sintel::read_disparity(&sample.disparity)?,
                _ => pfm::read(&sample.disparity)?,
            };
            let valid = map.data.iter().map(|d| d.is_finite() && *d > 0.0).collect();
            GroundTruth { width: map.width, height: map.height, disparity: map.data, valid }
        }
    };
    check_size(&sample.disparity, (gt.width, gt.height), size)?;
    let Some(occ_path) = &sample.occlusion else {
        return Ok(Truth { gt, occluded: None });
    };
    let occluded = match dataset {
        // occluded = has ground truth in disp_occ but not in disp_noc
        Dataset::Kitti2015 => {
            let noc = kitti::read_disparity(occ_path)?;
            check_size(occ_path, (noc.width, noc.height), size)?;
            gt.valid.iter().zip(&noc.valid).map(|(occ, noc)| *occ && !noc).collect()
        }
        Dataset::Middlebury => {
            let (w, h, mask) = middlebury::read_mask(occ_path)?;
            check_size(occ_path, (w, h), size)?;
            for (valid, class) in gt.valid.iter_mut().zip(&mask) {
                *valid &= *class != middlebury::MaskClass::Unknown;
            }
            mask.iter().map(|c| *c == middlebury::MaskClass::Occluded).collect()
        }
        // white = occluded in both
        Dataset::Sceneflow | Dataset::Sintel => {
            let mask = png::open(occ_path, "occlusion PNG")?.to_luma8();
            check_size(occ_path, (mask.width() as usize, mask.height() as usize), size)?;
            mask.into_raw().into_iter().map(|v| v > 0).collect()
        }
    };
    Ok(Truth { gt, occluded: Some(occluded) })
}

fn percent(v: f64) -> String {
    if v.is_nan() { "n/a".into() } else { format!("{:.2}%", 100.0 * v) }
}

fn describe(name: &str, m: &Metrics) -> String {
    let iou = m.occ_iou.map_or("n/a".into(), |v| format!("{v:.4}"));
    format!(
        "{name:<24} EPE {:>8.4}  3px {:>7}  D1 {:>7}  occ IoU {iou:>6}  ({} px)",
        m.epe,
        percent(m.px3),
        percent(m.d1),
        m.n_valid
    )
}

fn metrics_json(m: &Metrics) -> serde_json::Value {
    json!({ "epe": m.epe, "px3": m.px3, "d1": m.d1, "occ_iou": m.occ_iou, "n_valid": m.n_valid })
}

pub fn run(args: EvalArgs) -> Result<()> {
    let mut found = samples(args.dataset, &args.dir)?;
    if let Some(limit) = args.limit {
        found.truncate(limit);
    }
    if let Some(path) = &args.json {
        check_writable(path)?;
    }
    let model = args.model.load()?;
    let bar = progress::bar(found.len(), "eval");
    let mut per_image = Vec::with_capacity(found.len());
    let mut failed = Vec::new();
    for sample in &found {
        bar.set_message(sample.pair.name.clone());
        // A file that cannot be read (corrupt, or declaring a size over a limit) is reported,
        // and the other samples go on; the run then fails, listing it.
        match evaluate(&model, args.dataset, sample).with_context(|| format!("pair `{}`", sample.pair.name)) {
            Ok(m) => {
                bar.suspend(|| println!("{}", describe(&sample.pair.name, &m)));
                per_image.push((sample.pair.name.clone(), m));
            }
            Err(err) => {
                bar.suspend(|| eprintln!("failed: {}", one_line(&err)));
                failed.push(sample.pair.name.clone());
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let all: Vec<Metrics> = per_image.iter().map(|(_, m)| *m).collect();
    let total = metrics::aggregate(&all);
    println!("{}", describe(&format!("total ({} images)", all.len()), &total));
    if let Some(path) = &args.json {
        let images: Vec<serde_json::Value> = per_image
            .iter()
            .map(|(name, m)| {
                let mut value = metrics_json(m);
                value["name"] = json!(name);
                value
            })
            .collect();
        let report = json!({
            "dataset": format!("{:?}", args.dataset).to_lowercase(),
            "weights": args.model.weights_path()?.display().to_string(),
            "images": images,
            "total": metrics_json(&total),
            "failed": failed,
        });
        let text = serde_json::to_string_pretty(&report).context("cannot serialise the report")?;
        write_atomic(path, text.as_bytes())?;
    }
    if !failed.is_empty() {
        bad_input!("{} of {} pair(s) failed: {}", failed.len(), found.len(), failed.join(", "));
    }
    Ok(())
}

/// The metrics of one sample: its pair through the model, against its ground truth.
fn evaluate(model: &cstr_core::Model, dataset: Dataset, sample: &Sample) -> Result<Metrics> {
    let left = load_image(&sample.pair.left)?;
    let right = load_image(&sample.pair.right)?;
    let truth = read_truth(dataset, sample, (left.width, left.height))?;
    let pred = model.predict_normalized(&left, &right)?;
    Ok(metrics::compute(
        &pred.disparity,
        &truth.gt.disparity,
        Some(&truth.gt.valid),
        Some(&pred.occlusion),
        truth.occluded.as_deref(),
    ))
}
