//! The real embed-server serving the tiny Sa2VA checkpoint of the golden
//! fixture `tests/fixtures/sa2va.tar.xz` (made by
//! `tests/parity/make_sa2va.py` with Sa2VA's own remote code): `/v1/embed`
//! with an image and a prompt gives the mean of the remote code's hidden
//! states at layer -2 over the prompt positions and over its greedy
//! answer's positions, for the `qwen_chat` and Sa2VA-4B's `phi3_chat`
//! checkpoints; images of different tile counts in one batch equal
//! the items one by one; and `/v1/embeddings` with chat messages equals
//! `/v1/embed`.

use promptlam_tests::{Served, check_vlm_routes, sa2va_models};

#[test]
fn sa2va_serves_the_remote_codes_hidden_states_on_both_routes() {
    check_vlm_routes(
        &sa2va_models(),
        &[
            Served {
                folder: "sa2va",
                model: "sa2va",
                model_type: "sa2va_chat",
            },
            Served {
                folder: "sa2va-phi3",
                model: "sa2va-phi3",
                model_type: "sa2va_chat",
            },
        ],
        ["wide", "tall", "frame"],
    );
}
