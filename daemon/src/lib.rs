//! compassd daemon library.
