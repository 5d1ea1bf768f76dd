//! Every error a user can meet says what is wrong and what to do.
