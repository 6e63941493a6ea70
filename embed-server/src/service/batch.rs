//! The inference thread's work on one batch: one forward per tower for the
//! items' prompt outputs, one batched generation for their generated
//! outputs, then every output of every item pooled from the tapped hidden
//! states.
//!
//! A batch mixes requests, so one item must never fail the others: when a
//! batched forward or generation fails, its items are run again one by
//! one, and only those that fail alone get the error.

use candle_core::{DType, Tensor};

use super::{Embedding, ItemPlan, ResolvedOutput, ServiceError, Ticket};
use crate::metrics::Metrics;
use crate::models::{Answer, BatchHiddenStates, EmbedModel, ModelError, Prepared, Taps, Tower};
use crate::pooling;

/// One queued item: the family's prepared input, what to do with it, its
/// place in its request (for errors), and whether its request still wants
/// it.
pub struct Job<I> {
    pub index: usize,
    pub prepared: Prepared<I>,
    pub plan: ItemPlan,
    pub ticket: Ticket,
}

/// Every output slot of every job of a batch.
type Slots = Vec<Vec<Option<Result<Embedding, ServiceError>>>>;

/// Runs `jobs` and returns, per job, its embeddings in output order. An
/// item that fails (alone) fails only itself. `between` runs before every
/// step of a generation (the engine serves quick items there).
pub fn run_batch<M: EmbedModel>(
    model: &M,
    jobs: Vec<Job<M::Input>>,
    metrics: &Metrics,
    between: &(dyn Fn() + Sync),
) -> Vec<Result<Vec<Embedding>, ServiceError>> {
    let mut slots: Slots = jobs
        .iter()
        .map(|j| vec![None; j.plan.outputs.len()])
        .collect();
    for tower in Tower::ALL {
        let group: Vec<usize> = (0..jobs.len())
            .filter(|&i| jobs[i].prepared.tower == tower && !jobs[i].plan.prompt_taps.is_empty())
            .collect();
        if !group.is_empty() {
            run_forward(model, tower, &jobs, &group, metrics, &mut slots);
        }
    }
    let group: Vec<usize> = (0..jobs.len())
        .filter(|&i| !jobs[i].plan.answer_taps.is_empty())
        .collect();
    if !group.is_empty() {
        run_generation(model, &jobs, &group, metrics, between, &mut slots);
    }
    slots
        .into_iter()
        .map(|outputs| {
            outputs
                .into_iter()
                .map(|r| {
                    r.unwrap_or_else(|| Err(ServiceError::Model("an output was not run".into())))
                })
                .collect()
        })
        .collect()
}

/// The prompt outputs of the `group` of `jobs` (all of `tower`): one
/// forward; if it fails, one per item.
fn run_forward<M: EmbedModel>(
    model: &M,
    tower: Tower,
    jobs: &[Job<M::Input>],
    group: &[usize],
    metrics: &Metrics,
    slots: &mut Slots,
) {
    let taps = group
        .iter()
        .fold(Taps::default(), |t, &i| t.union(&jobs[i].plan.prompt_taps));
    let inputs: Vec<&M::Input> = group.iter().map(|&i| &jobs[i].prepared.input).collect();
    metrics.record_passes("forward", group.len());
    match model.forward(tower, &inputs, &taps) {
        Ok(hidden) => {
            for (row, &i) in group.iter().enumerate() {
                fill(&mut slots[i], &jobs[i].plan, true, |out| {
                    pool_output(&hidden, row, out, tower)
                });
            }
        }
        Err(e) if group.len() == 1 => {
            let err = item_err(&jobs[group[0]], e);
            fill(&mut slots[group[0]], &jobs[group[0]].plan, true, |_| {
                Err(err.clone())
            });
        }
        Err(_) => {
            for &i in group {
                run_forward(model, tower, jobs, &[i], metrics, slots);
            }
        }
    }
}

/// The generated outputs of the `group` of `jobs`: one batched generation;
/// if it fails as a whole, one per item.
fn run_generation<M: EmbedModel>(
    model: &M,
    jobs: &[Job<M::Input>],
    group: &[usize],
    metrics: &Metrics,
    between: &(dyn Fn() + Sync),
    slots: &mut Slots,
) {
    let taps = group
        .iter()
        .fold(Taps::default(), |t, &i| t.union(&jobs[i].plan.answer_taps));
    let alive: Vec<_> = group
        .iter()
        .map(|&i| {
            let ticket = &jobs[i].ticket;
            move || {
                between();
                ticket.is_live()
            }
        })
        .collect();
    let requests: Vec<Answer<'_, M::Input>> = group
        .iter()
        .zip(&alive)
        .map(|(&i, keep_going)| Answer {
            input: &jobs[i].prepared.input,
            max_new_tokens: jobs[i].plan.max_new_tokens,
            keep_going,
        })
        .collect();
    metrics.record_passes("generate", group.len());
    let answers: Vec<Result<BatchHiddenStates, ServiceError>> =
        match model.generate(&requests, &taps) {
            Ok(rows) if rows.len() == group.len() => rows
                .into_iter()
                .zip(group)
                .map(|(r, &i)| r.map_err(|e| answer_err(&jobs[i], e)))
                .collect(),
            Ok(rows) => vec![
                Err(ServiceError::Model(format!(
                    "the model answered {} rows for {}",
                    rows.len(),
                    group.len()
                )));
                group.len()
            ],
            Err(_) if group.len() > 1 => {
                for &i in group {
                    run_generation(model, jobs, &[i], metrics, between, slots);
                }
                return;
            }
            Err(e) => vec![Err(answer_err(&jobs[group[0]], e))],
        };
    for (&i, answer) in group.iter().zip(&answers) {
        let tower = jobs[i].prepared.tower;
        fill(&mut slots[i], &jobs[i].plan, false, |out| {
            let hidden = answer.as_ref().map_err(Clone::clone)?;
            pool_output(hidden, 0, out, tower)
        });
    }
}

/// A model's complaint about one item, named by its place in its request.
fn item_err<I>(job: &Job<I>, e: ModelError) -> ServiceError {
    let field = if job.prepared.tower == Tower::Vision {
        "image"
    } else {
        "prompt"
    };
    ServiceError::from_item(job.index, field, e)
}

/// Why an item got no answer: its length limit names `max_new_tokens`,
/// anything else the item.
fn answer_err<I>(job: &Job<I>, e: ModelError) -> ServiceError {
    match e {
        ModelError::TooManyNewTokens { .. } => {
            ServiceError::from_model(Some("max_new_tokens".into()), e.to_string(), e)
        }
        e => item_err(job, e),
    }
}

/// Fills the slots of `plan`'s outputs pooled from the forward pass
/// (`forward`) or from the answer with `pool`.
fn fill(
    slots: &mut [Option<Result<Embedding, ServiceError>>],
    plan: &ItemPlan,
    forward: bool,
    mut pool: impl FnMut(&ResolvedOutput) -> Result<Embedding, ServiceError>,
) {
    for (slot, out) in slots.iter_mut().zip(&plan.outputs) {
        if out.source.is_forward() == forward {
            *slot = Some(pool(out));
        }
    }
}

fn model_err(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Model(e.to_string())
}

/// One output of row `row`.
fn pool_output(
    hidden: &BatchHiddenStates,
    row: usize,
    out: &ResolvedOutput,
    tower: Tower,
) -> Result<Embedding, ServiceError> {
    let layer = hidden
        .layer(out.layer)
        .ok_or_else(|| ServiceError::Model(format!("hidden state {} was not tapped", out.layer)))?;
    let states = layer.narrow(0, row, 1).map_err(model_err)?;
    let mask = hidden.mask.narrow(0, row, 1).map_err(model_err)?;
    let n_tokens = mask
        .to_dtype(DType::F32)
        .and_then(|m| m.sum_all())
        .and_then(|m| m.to_scalar::<f32>())
        .map_err(model_err)? as usize;
    let pooled = pooling::pool(&states, &mask, out.reduce, out.normalize).map_err(model_err)?;
    let vector = pooled
        .squeeze(0)
        .and_then(|v| v.to_dtype(DType::F32))
        .and_then(|v: Tensor| v.to_vec1::<f32>())
        .map_err(model_err)?;
    if vector.iter().any(|v| !v.is_finite()) {
        return Err(ServiceError::Model(
            "the model produced NaN or infinity (try --dtype f32)".into(),
        ));
    }
    Ok(Embedding {
        vector,
        n_tokens,
        tower,
    })
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use candle_core::Device;

    use super::*;
    use crate::models::{ImageSize, ModelInfo};
    use crate::pooling::{Reduce, Source};
    use crate::service::ResolvedOutput;

    /// A text model whose item is one number, hidden state `[x]`; a batch
    /// holding a negative number fails as a whole, as a batch holding a
    /// bad item fails in a real model.
    struct Fussy(ModelInfo);

    impl Fussy {
        fn new() -> Self {
            Self(ModelInfo {
                model_type: "fussy".into(),
                hidden_size: 1,
                num_hidden_states: 1,
                image_size: ImageSize {
                    height: 0,
                    width: 0,
                },
                num_image_tokens: 0,
                promptable: false,
                text_only: true,
                has_text_tower: false,
                text: None,
                can_generate: true,
                otter: None,
                lora: None,
            })
        }
    }

    fn states(batch: &[f32]) -> crate::models::Result<BatchHiddenStates> {
        if batch.iter().any(|&x| x < 0.0) {
            return Err(ModelError::InvalidInput(
                "272 image tokens for 136 image features".into(),
            ));
        }
        let layer = Tensor::from_vec(batch.to_vec(), (batch.len(), 1, 1), &Device::Cpu)?;
        BatchHiddenStates::right_padded(Taps::new([0]), vec![layer], &vec![1; batch.len()])
    }

    impl EmbedModel for Fussy {
        type Input = f32;

        fn info(&self) -> &ModelInfo {
            &self.0
        }

        fn prepare(
            &self,
            _: Option<&image::DynamicImage>,
            _: Option<&str>,
        ) -> crate::models::Result<Prepared<f32>> {
            unreachable!("the test queues prepared jobs")
        }

        fn forward(
            &self,
            _: Tower,
            batch: &[&f32],
            _: &Taps,
        ) -> crate::models::Result<BatchHiddenStates> {
            states(&batch.iter().map(|&&x| x).collect::<Vec<_>>())
        }

        fn generate(
            &self,
            batch: &[Answer<'_, f32>],
            _: &Taps,
        ) -> crate::models::Result<Vec<crate::models::Result<BatchHiddenStates>>> {
            let xs: Vec<f32> = batch.iter().map(|a| *a.input).collect();
            states(&xs)?;
            // As a decoder asks before its (here: one) step.
            if !batch.iter().all(|a| (a.keep_going)()) {
                return Err(ModelError::Cancelled);
            }
            Ok(xs.iter().map(|&x| states(&[x])).collect())
        }
    }

    fn job(index: usize, x: f32, source: Source, ticket: &Ticket) -> Job<f32> {
        let output = ResolvedOutput {
            layer: 0,
            source,
            reduce: Reduce::Mean,
            normalize: false,
        };
        Job {
            index,
            prepared: Prepared {
                input: x,
                tower: Tower::Text,
                tokens: 1,
            },
            plan: ItemPlan::new(vec![output], 4),
            ticket: ticket.clone(),
        }
    }

    #[test]
    fn a_bad_item_fails_alone_in_forwards_and_generations() {
        let (ticket, _keep) = Ticket::new(Instant::now() + Duration::from_secs(60));
        for source in [Source::Prompt, Source::Generated] {
            let jobs = vec![
                job(0, 1.0, source, &ticket),
                job(3, -1.0, source, &ticket),
                job(0, 2.0, source, &ticket),
            ];
            let got = run_batch(&Fussy::new(), jobs, &Metrics::default(), &|| {});
            assert_eq!(got[0].as_ref().unwrap()[0].vector, [1.0], "{source:?}");
            assert_eq!(got[2].as_ref().unwrap()[0].vector, [2.0], "{source:?}");
            let err = got[1].as_ref().unwrap_err();
            assert!(
                matches!(err, ServiceError::Invalid { param: Some(p), message }
                    if p == "items[3].prompt" && message.contains("272 image tokens")),
                "{source:?}: {err:?}"
            );
        }
    }

    #[test]
    fn generation_calls_between_before_its_steps() {
        let (ticket, _keep) = Ticket::new(Instant::now() + Duration::from_secs(60));
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let between = || {
            calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        };
        let jobs = vec![job(0, 1.0, Source::Generated, &ticket)];
        let got = run_batch(&Fussy::new(), jobs, &Metrics::default(), &between);
        assert_eq!(got[0].as_ref().unwrap()[0].vector, [1.0]);
        assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 1);
    }
}
