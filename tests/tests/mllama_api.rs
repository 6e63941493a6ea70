//! The real embed-server serving the tiny Llama-3.2-Vision checkpoints of
//! `tests/parity/make_mllama.py` (the tiled vision model, the projector,
//! the decoder with cross-attention layers): `/v1/embed` with an image and
//! a prompt gives the mean of transformers' hidden states at layer -2 over
//! the prompt positions and over a greedy answer's positions, in the hub
//! layout and transformers 5's; images of different tile counts in one
//! batch equal the items one by one; and `/v1/embeddings` with chat
//! messages equals `/v1/embed`.

use promptlam_tests::{Served, check_vlm_routes, mllama_models};

#[test]
fn mllama_serves_transformers_hidden_states_on_both_routes() {
    check_vlm_routes(
        &mllama_models(),
        &[
            Served {
                folder: "mllama-hub",
                model: "mllama",
                model_type: "mllama",
            },
            Served {
                folder: "mllama",
                model: "mllama",
                model_type: "mllama",
            },
        ],
        ["frame", "tiny", "strip"],
    );
}
