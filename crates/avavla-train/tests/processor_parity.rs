//! Training and serving build the same model inputs for the same frame, state and prompt,
//! bit for bit: both go through the one processor (`avavla_model::processor`), training
//! from the dataset's frames and serving from an openpi request carrying those frames.

mod common;

use avavla_model::vla::StepInputs;
use avavla_model::VlaModel;
use avavla_serve::observation::{ObservationMapping, RequestAdapter};
use avavla_serve::protocol::{DType, NdArray, Value};
use avavla_train::batch::PreparedData;
use avavla_train::DataConfig;
use candle_core::{Device, Tensor};
use common::{open, sim_dataset, tiny_parts};

fn bits(t: &Tensor) -> Vec<u32> {
    let t = t.flatten_all().unwrap();
    match t.dtype() {
        candle_core::DType::U32 => t.to_vec1::<u32>().unwrap(),
        _ => t
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f32::to_bits)
            .collect(),
    }
}

fn assert_same(train: &StepInputs, serve: &StepInputs) {
    for (what, a, b) in [
        ("pixels", &train.pixels, &serve.pixels),
        ("proprio", &train.proprio, &serve.proprio),
        ("prompt_ids", &train.prompt_ids, &serve.prompt_ids),
    ] {
        assert_eq!(a.dims(), b.dims(), "{what}: shapes differ");
        assert!(bits(a) == bits(b), "{what}: values differ");
    }
    assert_eq!(train.prompt_lens, serve.prompt_lens);
}

#[test]
fn training_and_serving_build_the_same_model_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    // Recorded at 48 px for the 32 px `tiny` model: both paths resize the frames.
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 9, 48));
    let dev = Device::Cpu;
    let parts = tiny_parts(&ds, 2);
    let (model_cfg, tok, stats) = (&parts.model, &parts.tokenizer, parts.stats.clone());
    assert_eq!(model_cfg.image_size, 32);

    // Training: windows of one step from frame 0 of each episode.
    let data = DataConfig {
        start_stride: usize::MAX,
        ..Default::default()
    };
    let prepared =
        PreparedData::new(&ds, model_cfg, tok, stats.clone(), None, &data, &dev).unwrap();
    let mut batcher = prepared.batcher(1, &data, 0).unwrap();
    let refs = batcher.micro_batch(0, 2);
    let batch = batcher.load(0, &refs).unwrap();
    let trained = &batch.steps[0].inputs;

    // Serving: the same frames, raw state and task as openpi requests.
    let model = VlaModel::random(model_cfg, tok.clone(), 0, &dev).unwrap();
    let adapter =
        RequestAdapter::new(model_cfg, ObservationMapping::default(), Some(stats)).unwrap();
    let mapping = ObservationMapping::default();
    let observations: Vec<_> = refs
        .iter()
        .map(|r| {
            let ep = &ds.episodes[r.episode];
            let images = ep.images_at(0).unwrap();
            let mut doc: Vec<(String, Value)> = images
                .iter()
                .zip(&mapping.images)
                .map(|(img, key)| {
                    let arr = NdArray::new(
                        DType::U8,
                        vec![img.height, img.width, 3],
                        img.data.clone(),
                        false,
                    )
                    .unwrap();
                    (key.clone(), Value::NdArray(arr))
                })
                .collect();
            doc.push((
                mapping.state.clone(),
                Value::NdArray(NdArray::from_f32(vec![ep.state(0).len()], ep.state(0))),
            ));
            doc.push((
                mapping.prompt.clone(),
                Value::Str(ds.tasks[ep.task_indices[0]].clone()),
            ));
            adapter.openpi(&Value::Map(doc)).unwrap().observation
        })
        .collect();
    let served = model.inputs(&observations).unwrap();
    assert_same(trained, &served);
}
