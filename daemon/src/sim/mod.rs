//! The module simulator (in progress).
