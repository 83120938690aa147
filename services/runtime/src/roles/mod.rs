//! The role processes: `rodloop role plant|estimator|controller|replay --config FILE --prefix P
//! --out DIR [--core N] [--realtime]`, each a thin wrapper around its role library.
pub mod controller;
pub mod estimator;
pub mod plant;
pub mod poison;
pub mod replay;
pub mod serve;
