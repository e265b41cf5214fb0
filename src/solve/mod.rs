//! The extrinsic estimator: closed-form start, plane-to-plane baseline, maximum-likelihood joint
//! adjustment, the Cramér–Rao bound, coverage and the stop rule.
