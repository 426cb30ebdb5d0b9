"""IQ sample sources behind one protocol: USRP (UHD, optional), SigMF recordings; the emulator has its own."""

from polo.sdr.sources.base import Chunk, SampleSource
from polo.sdr.sources.sigmf_io import SigmfSource, SigmfWriter, recording_paths
from polo.sdr.sources.usrp import UsrpSource, import_uhd

__all__ = ["Chunk", "SampleSource", "SigmfSource", "SigmfWriter", "UsrpSource", "import_uhd", "recording_paths"]
