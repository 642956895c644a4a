//! MonoScene training objectives (weighted CE, Scene-Class Affinity, frustum proportion KL, relation BCE) and SSC metrics.
