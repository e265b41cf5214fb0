//! Camera driver: V4L2 capture, pixel-format conversion to 8-bit grey, frame-directory replay and a
//! synthetic source behind one source trait. Knows the camera and nothing of IPC.
