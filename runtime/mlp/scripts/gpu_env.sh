# Sourced by the device scripts beside it: installs the carried wheels (.gpu/w) once per machine
# into /tmp/site, points the dynamic linker at the machine's own torch, and unpacks the carried
# binary (.gpu/bin/lumos.xz, else .gpu/bin/lumos.gz; xz is 1.4 MB smaller, for the 64 MiB tree cap) to /tmp/bin/lumos. Sets TL (torch's lib folder) for LD_PRELOAD.
export PYTHONNOUSERSITE=1
mkdir -p /tmp/site /tmp/bin
[ -f /tmp/site/.done ] || { python3 -m pip install -q --no-deps --target /tmp/site .gpu/w/*.whl > /tmp/pip.log 2>&1 && touch /tmp/site/.done; }
export PYTHONPATH=/tmp/site
TL=$(python3 -c 'import torch,os;print(os.path.dirname(torch.__file__))')/lib
export LD_LIBRARY_PATH=$TL
# Through a rename: a script run beside another may unpack while the other's lumos runs ("text file busy").
{ [ -f .gpu/bin/lumos.xz ] && python3 -c 'import lzma,sys;sys.stdout.buffer.write(lzma.open(".gpu/bin/lumos.xz").read())' || gunzip -c .gpu/bin/lumos.gz; } > /tmp/bin/lumos.$$ && chmod +x /tmp/bin/lumos.$$ && mv -f /tmp/bin/lumos.$$ /tmp/bin/lumos
