fn main() {
    println!("ether: under construction");
}
