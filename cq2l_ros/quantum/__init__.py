"""Batched statevector simulation of the CQ2L ansatz, numpy only."""

from cq2l_ros.quantum.circuit import FINAL_GATES, LAYER_GATES, ReuploadingCircuit
from cq2l_ros.quantum.single_qubit import SingleQubitCircuit

__all__ = ["FINAL_GATES", "LAYER_GATES", "ReuploadingCircuit", "SingleQubitCircuit"]
