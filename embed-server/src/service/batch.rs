//! The inference thread's work on one batch: one forward per tower for the
//! items' prompt outputs, one batched generation for their generated
//! outputs, then every output of every item pooled from the tapped hidden
//! states.

use candle_core::{DType, Tensor};

use super::{Embedding, ItemPlan, ResolvedOutput, ServiceError, Ticket};
use crate::metrics::Metrics;
use crate::models::{Answer, BatchHiddenStates, EmbedModel, ModelError, Prepared, Taps, Tower};
use crate::pooling;

/// One queued item: the family's prepared input, what to do with it, and
/// whether its request still wants it.
pub struct Job<I> {
    pub prepared: Prepared<I>,
    pub plan: ItemPlan,
    pub ticket: Ticket,
}

/// Runs `jobs` and returns, per job, its embeddings in output order. A
/// failing forward fails its group's items; a failing answer its own item.
pub fn run_batch<M: EmbedModel>(
    model: &M,
    jobs: Vec<Job<M::Input>>,
    metrics: &Metrics,
) -> Vec<Result<Vec<Embedding>, ServiceError>> {
    let mut slots: Vec<Vec<Option<Result<Embedding, ServiceError>>>> = jobs
        .iter()
        .map(|j| vec![None; j.plan.outputs.len()])
        .collect();
    for tower in Tower::ALL {
        let group: Vec<usize> = (0..jobs.len())
            .filter(|&i| jobs[i].prepared.tower == tower && !jobs[i].plan.prompt_taps.is_empty())
            .collect();
        if group.is_empty() {
            continue;
        }
        let taps = group
            .iter()
            .fold(Taps::default(), |t, &i| t.union(&jobs[i].plan.prompt_taps));
        let inputs: Vec<&M::Input> = group.iter().map(|&i| &jobs[i].prepared.input).collect();
        metrics.record_passes("forward", group.len());
        let hidden = model.forward(tower, &inputs, &taps).map_err(model_err);
        for (row, &i) in group.iter().enumerate() {
            fill(&mut slots[i], &jobs[i].plan, true, |out| {
                let hidden = hidden.as_ref().map_err(Clone::clone)?;
                pool_output(hidden, row, out, tower)
            });
        }
    }
    let group: Vec<usize> = (0..jobs.len())
        .filter(|&i| !jobs[i].plan.answer_taps.is_empty())
        .collect();
    if !group.is_empty() {
        let taps = group
            .iter()
            .fold(Taps::default(), |t, &i| t.union(&jobs[i].plan.answer_taps));
        let alive: Vec<_> = group
            .iter()
            .map(|&i| {
                let ticket = &jobs[i].ticket;
                move || ticket.is_live()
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
        let answer_err = |e: ModelError| {
            ServiceError::from_model(Some("max_new_tokens".into()), e.to_string(), e)
        };
        let answers: Vec<Result<BatchHiddenStates, ServiceError>> =
            match model.generate(&requests, &taps) {
                Ok(rows) if rows.len() == group.len() => {
                    rows.into_iter().map(|r| r.map_err(answer_err)).collect()
                }
                Ok(rows) => vec![
                    Err(ServiceError::Model(format!(
                        "the model answered {} rows for {}",
                        rows.len(),
                        group.len()
                    )));
                    group.len()
                ],
                Err(e) => vec![Err(answer_err(e)); group.len()],
            };
        for (&i, answer) in group.iter().zip(&answers) {
            let tower = jobs[i].prepared.tower;
            fill(&mut slots[i], &jobs[i].plan, false, |out| {
                let hidden = answer.as_ref().map_err(Clone::clone)?;
                pool_output(hidden, 0, out, tower)
            });
        }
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
