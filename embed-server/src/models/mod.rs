//! Model families: image + prompt to hidden states.
