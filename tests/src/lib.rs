//! End-to-end and hardware-in-the-loop tests live in `tests/tests/`; this library holds the
//! helpers they share.
