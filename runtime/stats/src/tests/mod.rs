mod accumulate;
mod fit;
mod map_file;
mod util;
